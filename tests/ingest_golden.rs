//! Real files ingest exactly: the Bridge-V2 shards written by TFDS (read in place from
//! `../shared/fixtures`) and DROID 1.0.0 / 1.0.1 shards written by TFDS itself
//! (`scripts/make_droid_fixtures.py`). Every value of every source field is compared with the
//! golden files decoded by independent readers (the shared inspector, TensorFlow).

mod common;

use std::collections::HashMap;
use std::path::Path;

use arrow::array::{AsArray, RecordBatch};
use common::*;
use serde_json::Value;

/// Where a golden key is expected: canonical column for keys consumed whole, the camera
/// leaf for images, else the key itself.
fn column_for(key: &str, canonical: &HashMap<&str, &str>) -> String {
    if let Some(c) = canonical.get(key) {
        return c.to_string();
    }
    let leaf = key.rsplit('/').next().unwrap();
    if key.starts_with("steps/observation/") && leaf.contains("image") {
        return leaf.to_string();
    }
    key.to_string()
}

/// Compares every field of every golden record with the ingested tables; returns the number
/// of episodes checked.
fn check_golden(
    root: &Path,
    dataset: &str,
    golden: &Path,
    canonical: &HashMap<&str, &str>,
) -> usize {
    let golden: Value = serde_json::from_slice(&std::fs::read(golden).unwrap()).unwrap();
    let frames = read_table(root, "frames", dataset);
    let episodes = read_table(root, "episodes", dataset);
    let mut checked = 0;
    for (file, recs) in golden["files"].as_object().unwrap() {
        for (i, rec) in recs.as_array().unwrap().iter().enumerate() {
            let id = format!("{file}#{i}");
            let frows = episode_rows(&frames, &id);
            let erows = episode_rows(&episodes, &id);
            assert_eq!(erows.len(), 1, "episode {id} once in episodes");
            for (key, kv) in rec.as_object().unwrap() {
                let (batch, rows): (&RecordBatch, &Vec<usize>) = if key.starts_with("steps/") {
                    (&frames, &frows)
                } else {
                    (&episodes, &erows)
                };
                let name = column_for(key, canonical);
                let col = batch
                    .column_by_name(&name)
                    .unwrap_or_else(|| panic!("source key {key} has no column {name}"));
                let got: Vec<Val> = rows.iter().flat_map(|r| values(col, *r)).collect();
                let want = kv["values"].as_array().unwrap();
                match kv["kind"].as_str().unwrap() {
                    "float_list" => {
                        let want: Vec<Val> =
                            want.iter().map(|v| Val::F(v.as_f64().unwrap())).collect();
                        assert_eq!(got, want, "{id} {key}");
                    }
                    "int64_list" => {
                        let want: Vec<Val> =
                            want.iter().map(|v| Val::I(v.as_i64().unwrap())).collect();
                        assert_eq!(got, want, "{id} {key}");
                    }
                    "bytes_list" if key.contains("image") => {
                        let got: Vec<String> = got
                            .iter()
                            .map(|v| match v {
                                Val::B(b) => sha256(b),
                                o => panic!("{o:?}"),
                            })
                            .collect();
                        let want: Vec<String> = want
                            .iter()
                            .map(|v| v.as_str().unwrap().to_string())
                            .collect();
                        assert_eq!(got, want, "{id} {key}: image bytes byte-identical");
                    }
                    "bytes_list" => {
                        let want: Vec<Val> = want
                            .iter()
                            .map(|v| Val::S(v.as_str().unwrap().to_string()))
                            .collect();
                        assert_eq!(got, want, "{id} {key}");
                    }
                    "float_list_len_sum" => {
                        let sum: f64 = got
                            .iter()
                            .map(|v| match v {
                                Val::F(f) => *f,
                                o => panic!("{o:?}"),
                            })
                            .sum();
                        assert_eq!(
                            got.len() as u64,
                            want[0].as_u64().unwrap(),
                            "{id} {key} length"
                        );
                        assert_eq!(sum, want[1].as_f64().unwrap(), "{id} {key} sum");
                    }
                    other => panic!("unknown golden kind {other}"),
                }
            }
            checked += 1;
        }
    }
    checked
}

fn canonical_common() -> HashMap<&'static str, &'static str> {
    HashMap::from([
        ("steps/action", "action"),
        ("steps/language_instruction", "language"),
        ("steps/reward", "reward"),
        ("steps/discount", "discount"),
        ("steps/is_first", "is_first"),
        ("steps/is_last", "is_last"),
        ("steps/is_terminal", "is_terminal"),
    ])
}

fn f32s(batch: &RecordBatch, col: &str, row: usize) -> Vec<f64> {
    values(batch.column_by_name(col).unwrap(), row)
        .into_iter()
        .map(|v| match v {
            Val::F(f) => f,
            o => panic!("{o:?}"),
        })
        .collect()
}

#[test]
fn bridge_shards_ingest_exactly() {
    let Some(dir) = shared_fixture("bridge_dataset/1.0.0") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let summary = ingest_json(&root, "bridge", &[], &[&dir]);
    assert_eq!(summary["units_run"], 2);
    assert_eq!(summary["rows_written"], 500);
    assert_eq!(summary["quarantined"], 0);

    let frames = read_table(&root, "frames", "bridge");
    assert_eq!(frames.num_rows(), 500, "50 episodes x 10 steps");
    let splits = frames.column_by_name("split").unwrap().as_string::<i32>();
    assert_eq!(
        (0..500).filter(|i| splits.value(*i) == "train").count(),
        250
    );
    assert_eq!((0..500).filter(|i| splits.value(*i) == "val").count(), 250);
    let episodes = read_table(&root, "episodes", "bridge");
    assert_eq!(episodes.num_rows(), 50);

    let mut canonical = canonical_common();
    canonical.insert("steps/observation/state", "state");
    let n = check_golden(
        &root,
        "bridge",
        &data_fixture("bridge_golden.json"),
        &canonical,
    );
    assert_eq!(n, 50);

    // What formats.md verified on these bytes: the first step of the val shard's first record,
    // 64x64 JPEGs; and ee_pos = state[0:3], 5 Hz.
    let first = episode_rows(&frames, "bridge_dataset-val.tfrecord-00000-of-00001#0")[0];
    let state = f32s(&frames, "state", first);
    assert!(
        (state[0] - 0.2608).abs() < 1e-4 && (state[6] - 0.9982).abs() < 1e-4,
        "{state:?}"
    );
    assert_eq!(f32s(&frames, "ee_pos", first), state[..3].to_vec());
    let img = frames.column_by_name("image_0").unwrap().as_struct();
    assert_eq!(
        img.column_by_name("format")
            .unwrap()
            .as_string::<i32>()
            .value(first),
        "jpeg"
    );
    assert_eq!(
        img.column_by_name("height")
            .unwrap()
            .as_primitive::<arrow::datatypes::UInt32Type>()
            .value(first),
        64
    );
    assert_eq!(
        img.column_by_name("width")
            .unwrap()
            .as_primitive::<arrow::datatypes::UInt32Type>()
            .value(first),
        64
    );
    let hz = episodes
        .column_by_name("control_hz")
        .unwrap()
        .as_primitive::<arrow::datatypes::Float32Type>();
    assert_eq!(hz.value(0), 5.0);

    // Other tools read the output with no flowret code.
    if let Some(py) = python_with_readers() {
        let script = r#"
import sys, pyarrow.dataset as ds, duckdb
root = sys.argv[1]
t = ds.dataset(root + "/frames", format="parquet", partitioning="hive").to_table()
assert t.num_rows == 500, t.num_rows
assert set(t.column("dataset").to_pylist()) == {"bridge"}
n, e = duckdb.sql(f"SELECT count(*), count(DISTINCT episode_id) FROM read_parquet('{root}/frames/*/*.parquet', hive_partitioning=true) WHERE dataset = 'bridge'").fetchall()[0]
assert (n, e) == (500, 50), (n, e)
st = duckdb.sql(f"SELECT state[1] FROM read_parquet('{root}/frames/*/*.parquet') WHERE episode_id = 'bridge_dataset-val.tfrecord-00000-of-00001#0' AND step = 0").fetchall()[0][0]
assert abs(st - 0.2608) < 1e-4, st
print("python readers ok")
"#;
        let out = std::process::Command::new(&py)
            .args(["-c", script, root.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "pyarrow/duckdb: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn droid_1_0_0_and_1_0_1_round_trip_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    for (dataset, version, episodes_expected) in [("droid", "1.0.0", 4), ("droid101", "1.0.1", 2)] {
        let dir = data_fixture(&format!("droid/{version}"));
        let summary = ingest_json(&root, dataset, &[], &[&dir]);
        assert_eq!(summary["quarantined"], 0, "{summary}");
        let n = check_golden(
            &root,
            dataset,
            &dir.join("golden.json"),
            &canonical_common(),
        );
        assert_eq!(n, episodes_expected);

        let frames = read_table(&root, "frames", dataset);
        for row in 0..frames.num_rows() {
            // DROID's builder: action = action_dict.cartesian_position ++ gripper_position;
            // flowret's state is the observed counterpart and ee_pos its xyz.
            let cart = f32s(&frames, "steps/observation/cartesian_position", row);
            let grip = f32s(&frames, "steps/observation/gripper_position", row);
            assert_eq!(f32s(&frames, "state", row), [cart.clone(), grip].concat());
            assert_eq!(f32s(&frames, "ee_pos", row), cart[..3].to_vec());
            let acart = f32s(&frames, "steps/action_dict/cartesian_position", row);
            let agrip = f32s(&frames, "steps/action_dict/gripper_position", row);
            assert_eq!(f32s(&frames, "action", row), [acart, agrip].concat());
        }
        for cam in [
            "exterior_image_1_left",
            "exterior_image_2_left",
            "wrist_image_left",
        ] {
            let img = frames
                .column_by_name(cam)
                .unwrap_or_else(|| panic!("camera {cam}"))
                .as_struct();
            let h = img
                .column_by_name("height")
                .unwrap()
                .as_primitive::<arrow::datatypes::UInt32Type>();
            let w = img
                .column_by_name("width")
                .unwrap()
                .as_primitive::<arrow::datatypes::UInt32Type>();
            assert_eq!((h.value(0), w.value(0)), (180, 320));
        }
        let episodes = read_table(&root, "episodes", dataset);
        assert_eq!(
            episodes
                .column_by_name("mapping")
                .unwrap()
                .as_string::<i32>()
                .value(0),
            "droid"
        );
        assert_eq!(
            episodes
                .column_by_name("control_hz")
                .unwrap()
                .as_primitive::<arrow::datatypes::Float32Type>()
                .value(0),
            15.0
        );
        if version == "1.0.1" {
            let scene = episodes
                .column_by_name("episode_metadata/scene_id")
                .expect("1.0.1 metadata survives");
            assert_eq!(
                scene.data_type(),
                &arrow::datatypes::DataType::Int32,
                "declared int32, range-checked"
            );
        }
    }
    // The folder is called droid/ but the shards are named from dataset_info.json.
    let out = run_ok(&["sql", "--root", root.to_str().unwrap(), "--format", "csv",
        "SELECT dataset, count(*) AS n, min(source_file) AS f FROM episodes GROUP BY dataset ORDER BY dataset"]);
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(text, "dataset,n,f\ndroid,4,r2d2_faceblur-train.tfrecord-00000-of-00002\ndroid101,2,droid_101-train.tfrecord-00000-of-00001\n");
}
