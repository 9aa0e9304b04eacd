//! The `flow` stage on real files and real processes: every frame of the Bridge fixture gets
//! one flow row with the clipped gap; a SIGKILLed run resumes to identical output; new frames
//! files are processed alone; workers and thread counts do not change a byte; a picture that
//! does not decode quarantines its episode and keeps the rest.

mod common;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use arrow::array::{Array, AsArray, BinaryArray, RecordBatch, StructArray};
use common::*;

const SHARDS: usize = 8;

fn synth(dir: &Path, seed: u64) {
    synth_rlds(dir, SHARDS, 2, 30, seed);
}

fn flow_args(root: &Path, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = vec![
        "flow".into(),
        "--root".into(),
        root.display().to_string(),
        "--json".into(),
    ];
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

fn flow_json(root: &Path, extra: &[&str]) -> serde_json::Value {
    let args = flow_args(root, extra);
    let out = run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    serde_json::from_slice(&out.stdout).expect("flow --json prints JSON")
}

/// Relative path -> bytes of every flows file.
fn flows(root: &Path) -> Vec<(String, Vec<u8>)> {
    parquet_files(&root.join("flows"))
        .into_iter()
        .map(|p| {
            (
                p.strip_prefix(root).unwrap().display().to_string(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect()
}

fn done_records(root: &Path, dataset: &str) -> usize {
    std::fs::read_dir(root.join("_jobs/flow").join(dataset))
        .map(|d| {
            d.flatten()
                .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
                .count()
        })
        .unwrap_or(0)
}

fn bridge_root(tmp: &Path) -> Option<PathBuf> {
    let src = shared_fixture("bridge_dataset/1.0.0")?;
    let root = tmp.join("root");
    ingest_json(&root, "bridge", &[], &[&src]);
    Some(root)
}

#[test]
fn every_bridge_frame_gets_one_flow_with_the_clipped_gap() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(root) = bridge_root(tmp.path()) else {
        return;
    };
    // The defaults: half precision on a 64x64 grid (the 128x128 estimate block-averaged).
    let s = flow_json(&root, &[]);
    assert_eq!(s["units_run"], 2, "{s}");
    assert_eq!(s["rows_written"], 500);
    // One flow row per frame, joined on the frame key, with k_effective = min(k, T-1-t).
    let csv = sql_csv(
        &root,
        "SELECT count(*) AS frames, count(fl.step) AS with_flow, \
                sum(CASE WHEN fl.k_effective = least(8, f.episode_len - 1 - f.step) THEN 1 ELSE 0 END) AS right_gap, \
                sum(CASE WHEN f.step = f.episode_len - 1 AND fl.max_magnitude = 0 THEN 1 ELSE 0 END) AS still_last, \
                sum(CASE WHEN f.step = f.episode_len - 1 THEN 1 ELSE 0 END) AS last, \
                min(fl.camera) AS camera, min(fl.width) AS w, max(fl.height) AS h \
         FROM frames f LEFT JOIN flows fl \
           ON f.dataset = fl.dataset AND f.split = fl.split AND f.episode_id = fl.episode_id AND f.step = fl.step",
    );
    assert_eq!(
        csv.lines().nth(1).unwrap(),
        "500,500,500,50,50,image_0,64,64",
        "{csv}"
    );
    assert_eq!(
        sql_csv(&root, "SELECT count(*) FROM (SELECT episode_id, step FROM flows GROUP BY 1, 2 HAVING count(*) > 1)")
            .lines()
            .nth(1)
            .unwrap(),
        "0",
        "no frame has two flow rows"
    );
    // The robot moves: frames with the full gap (2 of each 10-step episode) show motion, and
    // magnitudes are sane.
    let csv = sql_csv(
        &root,
        "SELECT count(*), sum(CASE WHEN max_magnitude > 0.5 THEN 1 ELSE 0 END), max(max_magnitude) < 128, \
                bool_and(mean_magnitude <= max_magnitude) FROM flows WHERE k_effective = 8",
    );
    let row: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
    assert_eq!(row[0], "100", "{csv}");
    assert!(row[1].parse::<u64>().unwrap() >= 90, "{csv}");
    assert_eq!(&row[2..], ["true", "true"], "{csv}");

    // The stored field is f16 on the 64x64 grid, plain (DuckDB reads no byte-split f16).
    check_stored_flows(&root, 64, arrow::datatypes::DataType::Float16, false);
    read_with_pyarrow_and_duckdb(&root, "halffloat", 64);

    let again = flow_json(&root, &[]);
    assert_eq!(again["units_run"], 0);
    assert_eq!(again["units_skipped"], 2);

    // Another precision or grid is another configuration: every unit runs again. The whole
    // field in f32, its values byte-split.
    let f32 = flow_json(&root, &["--precision", "f32", "--store-pool", "1"]);
    assert_eq!(f32["units_run"], 2);
    check_stored_flows(&root, 128, arrow::datatypes::DataType::Float32, true);
    read_with_pyarrow_and_duckdb(&root, "float", 128);
}

/// Every flows file of `root` stores `side x side` fields of `item`, carries flows version
/// 1.1, and writes its values in BYTE_STREAM_SPLIT exactly when `split`.
fn check_stored_flows(root: &Path, side: usize, item: arrow::datatypes::DataType, split: bool) {
    use parquet::file::reader::FileReader;
    let batch = read_table(root, "flows", "bridge");
    let flow = batch.column_by_name("flow").unwrap().as_fixed_size_list();
    assert_eq!(flow.value_length() as usize, 2 * side * side);
    assert_eq!(flow.values().data_type(), &item);
    for path in flowret::store::local_files(&root.join("flows")) {
        let arrow_meta = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            std::fs::File::open(&path).unwrap(),
        )
        .unwrap()
        .schema()
        .metadata()
        .clone();
        assert_eq!(
            arrow_meta.get("flowret.schema_version").map(String::as_str),
            Some("1.1"),
            "flows files carry their own minor version"
        );
        let reader = parquet::file::serialized_reader::SerializedFileReader::new(
            std::fs::File::open(&path).unwrap(),
        )
        .unwrap();
        let md = reader.metadata();
        let leaf = md
            .file_metadata()
            .schema_descr()
            .columns()
            .iter()
            .position(|c| c.path().string() == "flow.list.item")
            .expect("flow leaf");
        for rg in md.row_groups() {
            let encodings = rg.column(leaf).encodings().collect::<Vec<_>>();
            assert_eq!(
                encodings.contains(&parquet::basic::Encoding::BYTE_STREAM_SPLIT),
                split,
                "{}: {encodings:?}",
                path.display()
            );
        }
    }
}

/// pyarrow and DuckDB read all 500 flows rows of the Bridge root, with the item type and
/// field size expected.
fn read_with_pyarrow_and_duckdb(root: &Path, item: &str, side: usize) {
    let Some(py) = python_with_readers() else {
        return;
    };
    let dir = root.join("flows");
    let n = 2 * side * side;
    let script = format!(
        "import pyarrow.dataset as ds, duckdb\n\
         t = ds.dataset('{d}', format='parquet', partitioning='hive').to_table()\n\
         assert t.num_rows == 500, t.num_rows\n\
         assert str(t.schema.field('flow').type) == 'fixed_size_list<item: {item}>[{n}]', t.schema.field('flow').type\n\
         n = duckdb.sql(\"SELECT count(*) FROM read_parquet('{d}/*/*.parquet', hive_partitioning=true) WHERE len(flow) = {n} AND flow[1] IS NOT NULL\").fetchall()[0][0]\n\
         assert n == 500, n\n\
         print('ok')\n",
        d = dir.display()
    );
    let out = std::process::Command::new(py)
        .args(["-c", &script])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "pyarrow/duckdb read the {item} flows: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn killed_flow_resumes_to_identical_output() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data, 3);
    let reference = tmp.path().join("ref");
    ingest_json(&reference, "ds", &["--mapping", "droid"], &[&data]);
    let root = tmp.path().join("killed");
    ingest_json(&root, "ds", &["--mapping", "droid"], &[&data]);
    assert_eq!(flow_json(&reference, &[])["units_run"], SHARDS);
    let want = flows(&reference);

    let args = flow_args(&root, &["--threads", "1"]);
    kill_once(&args, Duration::from_secs(120), || {
        done_records(&root, "ds") >= 2
    });
    let done_at_kill = done_records(&root, "ds");
    assert!(
        done_at_kill < SHARDS,
        "killed mid-way ({done_at_kill} of {SHARDS})"
    );
    for (rel, _) in flows(&root) {
        read_parquet(&root.join(rel));
    }
    let s = flow_json(&root, &[]);
    assert_eq!(s["units_skipped"], done_at_kill);
    assert_eq!(s["units_run"], SHARDS - done_at_kill);
    assert_eq!(flows(&root), want, "resumed output is byte-identical");
    let leftovers: Vec<_> = flowret::store::local_files(&root.join("flows"))
        .into_iter()
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "staged files cleaned: {leftovers:?}");
}

#[test]
fn new_frames_run_alone_and_workers_or_threads_change_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    synth(&a, 1);
    synth(&b, 2);
    // Reference: both datasets, one run, every core.
    let reference = tmp.path().join("ref");
    ingest_json(&reference, "a", &["--mapping", "droid"], &[&a]);
    ingest_json(&reference, "b", &["--mapping", "droid"], &[&b]);
    assert_eq!(flow_json(&reference, &[])["units_run"], 2 * SHARDS);
    let want = flows(&reference);

    // Incremental: flows of `a`, then `b` arrives and only its files run.
    let root = tmp.path().join("inc");
    ingest_json(&root, "a", &["--mapping", "droid"], &[&a]);
    assert_eq!(flow_json(&root, &["--threads", "1"])["units_run"], SHARDS);
    ingest_json(&root, "b", &["--mapping", "droid"], &[&b]);
    let s = flow_json(&root, &["--threads", "1"]);
    assert_eq!(s["units_run"], SHARDS);
    assert_eq!(s["units_skipped"], SHARDS);
    assert!(s["ran"]
        .as_array()
        .unwrap()
        .iter()
        .all(|u| u.as_str().unwrap().starts_with("b/")));
    assert_eq!(
        flows(&root),
        want,
        "incremental equals from scratch, 1 thread equals 2"
    );

    // Two concurrent workers equal one.
    let two = tmp.path().join("two");
    ingest_json(&two, "a", &["--mapping", "droid"], &[&a]);
    ingest_json(&two, "b", &["--mapping", "droid"], &[&b]);
    let (sa, sb) = two_workers(
        &flow_args(&two, &["--shard", "0/2", "--threads", "1"]),
        &flow_args(&two, &["--threads", "1"]),
    );
    assert_eq!(sa["units_run"], SHARDS);
    assert_eq!(sb["units_run"], SHARDS);
    assert_eq!(flows(&two), want, "two workers equal one");
}

/// Rewrites one frames file with the picture of `(episode row index)` replaced by garbage.
fn corrupt_picture(file: &Path, camera: &str, row: usize) {
    let batch = read_parquet(file);
    let schema = batch.schema();
    let i = schema.index_of(camera).unwrap();
    let images = batch.column(i).as_struct();
    let bytes = images.column_by_name("bytes").unwrap().as_binary::<i32>();
    let new_bytes: BinaryArray = (0..bytes.len())
        .map(|r| {
            if r == row {
                Some(&b"\xFF\xD8\xFFnot a jpeg"[..])
            } else {
                Some(bytes.value(r))
            }
        })
        .collect();
    let mut cols: Vec<Arc<dyn Array>> = images.columns().to_vec();
    let bi = images
        .fields()
        .iter()
        .position(|f| f.name() == "bytes")
        .unwrap();
    cols[bi] = Arc::new(new_bytes);
    let new_images = StructArray::new(images.fields().clone(), cols, images.nulls().cloned());
    let mut columns = batch.columns().to_vec();
    columns[i] = Arc::new(new_images);
    let out = RecordBatch::try_new(schema.clone(), columns).unwrap();
    let f = std::fs::File::create(file).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(f, schema, None).unwrap();
    w.write(&out).unwrap();
    w.close().unwrap();
}

#[test]
fn a_picture_that_does_not_decode_quarantines_its_episode() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(root) = bridge_root(tmp.path()) else {
        return;
    };
    let part = parquet_files(&root.join("frames/dataset=bridge"))
        .into_iter()
        .find(|p| p.to_string_lossy().contains("train"))
        .unwrap();
    let batch = read_parquet(&part);
    let ids = batch
        .column_by_name("episode_id")
        .unwrap()
        .as_string::<i32>();
    let row = 37;
    let episode = ids.value(row).to_string();
    let episode_rows = (0..ids.len()).filter(|&r| ids.value(r) == episode).count();
    corrupt_picture(&part, "image_0", row);

    let fail = run(&flow_args(&root, &["--on-error", "fail"])
        .iter()
        .map(String::as_str)
        .collect::<Vec<_>>());
    assert!(!fail.status.success());
    let err = String::from_utf8_lossy(&fail.stderr);
    assert!(
        err.contains(&part.file_name().unwrap().to_string_lossy().to_string())
            && err.contains(&format!("episode {episode} step"))
            && err.contains("image_0"),
        "{err}"
    );
    let train_flows = root
        .join("flows/dataset=bridge")
        .join(part.file_name().unwrap());
    assert!(!train_flows.exists(), "no flows file for the failed unit");

    let s = flow_json(&root, &[]);
    assert_eq!(s["quarantined"], 1, "{s}");
    assert_eq!(s["rows_written"], 500 - episode_rows as u64);
    let csv = sql_csv(
        &root,
        "SELECT stage, key, reason FROM job_errors WHERE stage = 'flow'",
    );
    assert!(csv.contains(&format!("episode {episode} step")), "{csv}");
    assert_eq!(
        sql_csv(
            &root,
            &format!("SELECT count(*) FROM flows WHERE episode_id = '{episode}'")
        )
        .lines()
        .nth(1)
        .unwrap(),
        "0"
    );
}

#[test]
fn an_unknown_camera_or_dataset_is_named_with_what_exists() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(root) = bridge_root(tmp.path()) else {
        return;
    };
    let out = run(
        &flow_args(&root, &["--camera", "nope", "--on-error", "fail"])
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("\"nope\"") && err.contains("image_0"), "{err}");
    let out = run(&flow_args(&root, &["--dataset", "droid"])
        .iter()
        .map(String::as_str)
        .collect::<Vec<_>>());
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("\"droid\"") && err.contains("bridge"), "{err}");
}

#[test]
fn flow_vis_draws_fields_of_any_stored_size_and_precision() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(root) = bridge_root(tmp.path()) else {
        return;
    };
    let src = shared_fixture("bridge_dataset/1.0.0").unwrap();
    ingest_json(&root, "small", &[], &[&src]);
    flow_json(&root, &["--dataset", "bridge", "--precision", "f16"]);
    flow_json(&root, &["--dataset", "small", "--size", "64x48"]);
    // Two field sizes in one root: SQL shows the column as a variable-size list.
    for (dataset, (w, h)) in [("bridge", (64, 64)), ("small", (64, 48))] {
        let png = tmp.path().join(format!("{dataset}.png"));
        run_ok(&[
            "flow-vis",
            "--root",
            root.to_str().unwrap(),
            "--dataset",
            dataset,
            "--episode-id",
            "bridge_dataset-train.tfrecord-00000-of-00001#0",
            "--step",
            "3",
            "--out",
            png.to_str().unwrap(),
        ]);
        let img = image::open(&png).unwrap();
        assert_eq!((img.width(), img.height()), (4 * w, h), "{dataset}");
    }
}

#[test]
fn the_colour_mode_is_recorded_recomputes_the_flows_and_keeps_them_deterministic() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("a");
    synth_rlds(&data, 2, 2, 12, 3);
    let root = tmp.path().join("root");
    ingest_json(&root, "a", &["--mapping", "droid"], &[&data]);
    assert_eq!(flow_json(&root, &[])["units_run"], 2);
    let luma = flows(&root);
    let config = |root: &Path| -> serde_json::Value {
        let file = parquet_files(&root.join("flows")).remove(0);
        let builder = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            std::fs::File::open(file).unwrap(),
        )
        .unwrap();
        serde_json::from_str(&builder.schema().metadata()["flowret.flow"]).unwrap()
    };
    assert!(config(&root).get("color").is_none(), "luma adds no key");
    // Fusion: a new configuration, so every unit runs again, and its flows differ.
    let s = flow_json(&root, &["--color", "fuse", "--threads", "1"]);
    assert_eq!(s["units_run"], 2, "{s}");
    assert_eq!(config(&root)["color"], "fuse");
    let fused = flows(&root);
    assert_ne!(fused, luma, "the fused fields differ from luma's");
    // The same bytes again from scratch with every core.
    let again = tmp.path().join("again");
    ingest_json(&again, "a", &["--mapping", "droid"], &[&data]);
    flow_json(&again, &["--color", "fuse"]);
    assert_eq!(
        flows(&again),
        fused,
        "fused flows do not depend on the thread count"
    );
    // Back to luma: the first bytes again.
    assert_eq!(flow_json(&root, &[])["units_run"], 2);
    assert_eq!(flows(&root), luma);
}
