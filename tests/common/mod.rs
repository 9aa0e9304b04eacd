//! Helpers shared by the integration tests: the real binary, fixture paths, Parquet readers.
#![allow(dead_code)]

pub mod faults;
pub mod pipeline;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use arrow::array::{Array, ArrayRef, AsArray, RecordBatch};
use arrow::datatypes::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

/// The `flowret` binary built for these tests, or the one `FLOWRET_TEST_BIN` names (a copy, so
/// that a long run is not disturbed by a rebuild of the target folder).
pub fn flowret() -> Command {
    match std::env::var_os("FLOWRET_TEST_BIN") {
        Some(bin) => Command::new(bin),
        None => Command::new(env!("CARGO_BIN_EXE_flowret")),
    }
}

/// Runs flowret with `args`, returning its output.
pub fn run(args: &[&str]) -> Output {
    flowret().args(args).output().expect("flowret runs")
}

/// Runs flowret and asserts success.
pub fn run_ok(args: &[&str]) -> Output {
    let out = run(args);
    assert!(
        out.status.success(),
        "flowret {args:?} failed:\nstdout: {}\nstderr: {}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Runs `flowret ingest ... --json` and parses its summary.
pub fn ingest_json(
    root: &Path,
    dataset: &str,
    extra: &[&str],
    paths: &[&Path],
) -> serde_json::Value {
    let mut args: Vec<String> = vec![
        "ingest".into(),
        "--root".into(),
        root.display().to_string(),
        "--dataset".into(),
        dataset.into(),
        "--format".into(),
        "rlds".into(),
        "--json".into(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    args.extend(paths.iter().map(|p| p.display().to_string()));
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = run_ok(&refs);
    serde_json::from_slice(&out.stdout).expect("ingest --json prints JSON")
}

/// Runs `flowret sql --format csv` on `root` and returns the CSV text.
pub fn sql_csv(root: &Path, sql: &str) -> String {
    String::from_utf8(
        run_ok(&[
            "sql",
            "--root",
            root.to_str().unwrap(),
            "--format",
            "csv",
            sql,
        ])
        .stdout,
    )
    .unwrap()
}

/// The project's own committed fixtures.
pub fn data_fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data/fixtures")
        .join(rel)
}

/// A real fixture from `../shared/fixtures`, or `None` (the test says so and skips).
pub fn shared_fixture(rel: &str) -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/fixtures")
        .join(rel);
    if p.exists() {
        Some(p)
    } else {
        eprintln!("SKIPPED: shared fixture {} not found", p.display());
        None
    }
}

/// Every Parquet file under `dir`, sorted.
pub fn parquet_files(dir: &Path) -> Vec<PathBuf> {
    flowret::store::local_files(dir)
        .into_iter()
        .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
        .collect()
}

/// Reads one Parquet file into a single batch.
pub fn read_parquet(path: &Path) -> RecordBatch {
    let f = std::fs::File::open(path).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<RecordBatch> = reader.collect::<Result<_, _>>().unwrap();
    let schema = batches.first().map(|b| b.schema()).unwrap_or_else(|| {
        let f = std::fs::File::open(path).unwrap();
        ParquetRecordBatchReaderBuilder::try_new(f)
            .unwrap()
            .schema()
            .clone()
    });
    arrow::compute::concat_batches(&schema, &batches).unwrap()
}

/// Reads every file of `<root>/<table>/dataset=<dataset>/` into one batch.
pub fn read_table(root: &Path, table: &str, dataset: &str) -> RecordBatch {
    let files = parquet_files(&root.join(table).join(format!("dataset={dataset}")));
    assert!(!files.is_empty(), "no {table} files for {dataset}");
    let batches: Vec<RecordBatch> = files.iter().map(|f| read_parquet(f)).collect();
    arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap()
}

/// A scalar value pulled out of an Arrow column, for comparisons with golden JSON.
#[derive(Debug, Clone, PartialEq)]
pub enum Val {
    F(f64),
    I(i64),
    S(String),
    B(Vec<u8>),
}

/// Flattens row `row` of `col` into values (lists expand, images give their bytes).
pub fn values(col: &ArrayRef, row: usize) -> Vec<Val> {
    if col.is_null(row) {
        return vec![];
    }
    match col.data_type() {
        DataType::FixedSizeList(_, _) => {
            let l = col.as_fixed_size_list();
            let inner = l.value(row);
            (0..inner.len()).flat_map(|i| values(&inner, i)).collect()
        }
        DataType::List(_) => {
            let l = col.as_list::<i32>();
            let inner = l.value(row);
            (0..inner.len()).flat_map(|i| values(&inner, i)).collect()
        }
        DataType::Struct(_) => {
            let s = col.as_struct();
            values(s.column_by_name("bytes").expect("image struct"), row)
        }
        DataType::Float32 => vec![Val::F(
            col.as_primitive::<arrow::datatypes::Float32Type>()
                .value(row) as f64,
        )],
        DataType::Float64 => vec![Val::F(
            col.as_primitive::<arrow::datatypes::Float64Type>()
                .value(row),
        )],
        DataType::Boolean => vec![Val::I(col.as_boolean().value(row) as i64)],
        DataType::Utf8 => vec![Val::S(col.as_string::<i32>().value(row).to_string())],
        DataType::Binary => vec![Val::B(col.as_binary::<i32>().value(row).to_vec())],
        _ => {
            let c = arrow::compute::cast(col, &DataType::Int64).unwrap();
            vec![Val::I(
                c.as_primitive::<arrow::datatypes::Int64Type>().value(row),
            )]
        }
    }
}

/// Row indices of `episode_id` in a batch, ordered by `step` when present.
pub fn episode_rows(batch: &RecordBatch, episode_id: &str) -> Vec<usize> {
    let ids = batch
        .column_by_name("episode_id")
        .unwrap()
        .as_string::<i32>()
        .clone();
    let mut rows: Vec<usize> = (0..batch.num_rows())
        .filter(|i| ids.value(*i) == episode_id)
        .collect();
    if let Some(step) = batch.column_by_name("step") {
        let step = step.as_primitive::<arrow::datatypes::UInt32Type>().clone();
        rows.sort_by_key(|r| step.value(*r));
    }
    rows
}

/// sha256 hex of bytes.
pub fn sha256(b: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(b))
}

/// A Python interpreter with pyarrow and duckdb: `FLOWRET_PYTHON` or `python3`. `None` (with a
/// SKIPPED line) when there is none, unless `FLOWRET_REQUIRE_PYTHON_READERS=1` (as in CI),
/// where a missing reader is a failure.
pub fn python_with_readers() -> Option<String> {
    let py = std::env::var("FLOWRET_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = Command::new(&py)
        .args(["-c", "import pyarrow, duckdb"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if ok {
        return Some(py);
    }
    if std::env::var("FLOWRET_REQUIRE_PYTHON_READERS").as_deref() == Ok("1") {
        panic!("FLOWRET_REQUIRE_PYTHON_READERS=1 but {py} lacks pyarrow/duckdb");
    }
    eprintln!("SKIPPED: {py} lacks pyarrow and duckdb (set FLOWRET_PYTHON)");
    None
}

/// Runs two flowret workers at once: the first with `first` (which names its share with
/// `--shard 0/2`), the second with `second` and its share from a Kubernetes Indexed Job's
/// environment (`JOB_COMPLETION_INDEX=1`, `JOB_COMPLETION_COUNT=2`). Both must succeed; returns
/// their `--json` summaries.
pub fn two_workers(first: &[String], second: &[String]) -> (serde_json::Value, serde_json::Value) {
    use std::process::Stdio;
    let wa = flowret()
        .args(first)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let wb = flowret()
        .args(second)
        .env("JOB_COMPLETION_INDEX", "1")
        .env("JOB_COMPLETION_COUNT", "2")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let (oa, ob) = (
        wa.wait_with_output().unwrap(),
        wb.wait_with_output().unwrap(),
    );
    assert!(oa.status.success() && ob.status.success());
    (
        serde_json::from_slice(&oa.stdout).unwrap(),
        serde_json::from_slice(&ob.stdout).unwrap(),
    )
}

/// Whether a training run under `runs` (a `models/_runs` or `policies/_runs` folder) has
/// written its checkpoint.
pub fn has_checkpoint(runs: &Path) -> bool {
    std::fs::read_dir(runs)
        .into_iter()
        .flatten()
        .flatten()
        .any(|d| d.path().join("checkpoint.safetensors").exists())
}

/// Starts flowret with `args` and SIGKILLs it once `progressed()` holds (polled every 2 ms),
/// failing if it makes no progress within `timeout` or finishes before it can be killed.
pub fn kill_once(args: &[String], timeout: std::time::Duration, progressed: impl Fn() -> bool) {
    use std::process::Stdio;
    let mut child = flowret()
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + timeout;
    while !progressed() {
        assert!(
            std::time::Instant::now() < deadline,
            "{args:?} made no progress"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "{args:?} finished before it could be killed: make the set larger"
        );
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
}

/// Writes a synthetic DROID-spec RLDS set (`flowret synth-rlds`) into `dir`.
pub fn synth_rlds(dir: &Path, shards: usize, episodes_per_shard: usize, steps: usize, seed: u64) {
    run_ok(&[
        "synth-rlds",
        "--out",
        dir.to_str().unwrap(),
        "--shards",
        &shards.to_string(),
        "--episodes-per-shard",
        &episodes_per_shard.to_string(),
        "--steps",
        &steps.to_string(),
        "--seed",
        &seed.to_string(),
    ]);
}

/// Writes a synthetic RLDS set (`episodes_per_shard` episodes of 12 steps per shard), ingests
/// it as `dataset` under `root` and computes its 32x32 flows at k = 2: a small dataset for the
/// VAE and retrieval stages.
pub fn add_flow_dataset(
    root: &Path,
    work: &Path,
    dataset: &str,
    shards: usize,
    episodes_per_shard: usize,
    seed: u64,
) {
    let src = work.join(format!("src-{dataset}"));
    synth_rlds(&src, shards, episodes_per_shard, 12, seed);
    ingest_json(root, dataset, &[], &[&src]);
    run_ok(&[
        "flow",
        "--root",
        root.to_str().unwrap(),
        "--dataset",
        dataset,
        "--size",
        "32",
        "--k",
        "2",
    ]);
}

/// A root under `work` with each `(dataset, shards, episodes per shard, seed)` of `datasets`
/// ingested with flows ([`add_flow_dataset`]), a tiny VAE trained on them and every embedding.
pub fn root_with_embeddings(work: &Path, datasets: &[(&str, usize, usize, u64)]) -> PathBuf {
    let root = work.join("root");
    for &(name, shards, episodes, seed) in datasets {
        add_flow_dataset(&root, work, name, shards, episodes, seed);
    }
    let mut train = vec![
        "train-vae",
        "--root",
        root.to_str().unwrap(),
        "--steps",
        "20",
    ];
    train.extend_from_slice(TINY_VAE);
    run_ok(&train);
    run_ok(&["embed", "--root", root.to_str().unwrap()]);
    root
}

/// `train-vae` options for a tiny network so tests train in seconds: 16x16 inputs (the 32x32
/// flows of [`add_flow_dataset`] pooled by 2).
pub const TINY_VAE: &[&str] = &[
    "--batch",
    "8",
    "--channels",
    "4,8",
    "--latent",
    "4",
    "--pool",
    "2",
    "--eval-every",
    "10",
    "--val-fraction",
    "0.3",
];
