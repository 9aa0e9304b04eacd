//! `flowret ingest --format lerobot` on a LeRobot v3.0 dataset written by lerobot itself
//! (`data/fixtures/lerobot/images/`, made by `scripts/make_lerobot_fixture.py`): every frame
//! read back exactly (pixels, state, action, task text, episode boundaries), the other features
//! kept, and the datasets it cannot read refused with the file and the reason.

mod common;

use std::path::Path;

use arrow::array::{Array, AsArray, StructArray};
use arrow::datatypes::{Float32Type, UInt32Type};
use common::*;
use sha2::Digest;

fn ingest(root: &Path, dataset: &str, dir: &Path) -> std::process::Output {
    run(&[
        "ingest",
        "--root",
        root.to_str().unwrap(),
        "--dataset",
        dataset,
        "--format",
        "lerobot",
        "--json",
        dir.to_str().unwrap(),
    ])
}

#[test]
fn a_dataset_lerobot_wrote_ingests_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let fixture = data_fixture("lerobot/images");
    let golden: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data_fixture("lerobot/images.golden.json")).unwrap())
            .unwrap();
    let out = ingest(&root, "lr", &fixture);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let expected = golden["frames"].as_array().unwrap();
    assert_eq!(report["rows_written"], expected.len(), "{report}");

    let frames = read_table(&root, "frames", "lr");
    assert_eq!(frames.num_rows(), expected.len());
    let col = |name: &str| {
        frames
            .column_by_name(name)
            .unwrap_or_else(|| panic!("no column {name}"))
            .clone()
    };
    let (episode, step, language) = (col("episode_id"), col("step"), col("language"));
    let (episode, step, language) = (
        episode.as_string::<i32>(),
        step.as_primitive::<UInt32Type>(),
        language.as_string::<i32>(),
    );
    let vector = |name: &str, row: usize| -> Vec<f64> {
        let c = col(name);
        let l = c.as_fixed_size_list();
        l.value(row)
            .as_primitive::<Float32Type>()
            .values()
            .iter()
            .map(|v| *v as f64)
            .collect()
    };
    let camera = col("observation.images.front");
    let camera = camera.as_any().downcast_ref::<StructArray>().unwrap();
    let bytes = camera.column_by_name("bytes").unwrap().as_binary::<i32>();
    let formats = camera.column_by_name("format").unwrap().as_string::<i32>();
    for (row, g) in expected.iter().enumerate() {
        let e = g["episode_index"].as_u64().unwrap();
        assert_eq!(episode.value(row), format!("episode_{e:06}"), "row {row}");
        assert_eq!(step.value(row) as u64, g["frame_index"].as_u64().unwrap());
        assert_eq!(language.value(row), g["task"].as_str().unwrap());
        let f64s = |v: &serde_json::Value| -> Vec<f64> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        };
        assert_eq!(vector("state", row), f64s(&g["state"]), "row {row}");
        assert_eq!(vector("action", row), f64s(&g["action"]), "row {row}");
        assert_eq!(formats.value(row), "png");
        let pixels = image::load_from_memory(bytes.value(row)).unwrap().to_rgb8();
        assert_eq!(
            (pixels.height(), pixels.width()),
            (24, 32),
            "the writer's 24x32 picture"
        );
        assert_eq!(
            hex::encode(sha2::Sha256::digest(pixels.as_raw())),
            g["pixels_sha256"].as_str().unwrap(),
            "row {row}: the pixels lerobot was given"
        );
    }
    // The other features stay under their own names; next.reward is the reward.
    assert!(frames.column_by_name("observation.effort").is_some());
    assert!(frames.column_by_name("timestamp").is_some());
    let reward = col("reward");
    let reward = reward.as_primitive::<Float32Type>();
    assert_eq!(reward.value(6), 1.0, "the last frame of the first episode");
    assert_eq!(reward.value(5), 0.0);

    let csv = sql_csv(
        &root,
        "SELECT episode_id, num_steps, language, control_hz FROM episodes ORDER BY episode_id",
    );
    assert_eq!(
        csv,
        "episode_id,num_steps,language,control_hz\n\
         episode_000000,7,pick up the red block,15.0\n\
         episode_000001,5,open the drawer,15.0\n\
         episode_000002,9,pick up the red block,15.0\n"
    );
    let is_last = sql_csv(
        &root,
        "SELECT count(*) AS n FROM frames WHERE is_last AND step + 1 = episode_len",
    );
    assert_eq!(is_last, "n\n3\n");

    // Resumable like every ingest: the second run has nothing to do.
    let again: serde_json::Value =
        serde_json::from_slice(&ingest(&root, "lr", &fixture).stdout).unwrap();
    assert_eq!(again["units_run"], 0, "{again}");
}

/// A copy of the fixture with `info.json` edited by `edit`.
fn edited(work: &Path, edit: impl Fn(&mut serde_json::Value)) -> std::path::PathBuf {
    let dir = work.join("edited");
    let fixture = data_fixture("lerobot/images");
    for rel in [
        "meta/tasks.parquet",
        "meta/stats.json",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ] {
        let to = dir.join(rel);
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(fixture.join(rel), &to).unwrap();
    }
    let mut info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture.join("meta/info.json")).unwrap()).unwrap();
    edit(&mut info);
    std::fs::write(dir.join("meta/info.json"), info.to_string()).unwrap();
    dir
}

#[test]
fn video_cameras_and_older_layouts_are_refused_naming_the_file_and_why() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let video = edited(tmp.path(), |i| {
        i["features"]["observation.images.front"]["dtype"] = "video".into();
        i["features"]["observation.images.front"]["info"] =
            serde_json::json!({"video.codec": "av1"});
    });
    let out = ingest(&root, "v", &video);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("meta/info.json")
            && err.contains("observation.images.front")
            && err.contains("av1"),
        "{err}"
    );
    std::fs::remove_dir_all(&video).unwrap();
    let old = edited(tmp.path(), |i| i["codebase_version"] = "v2.1".into());
    let out = ingest(&root, "v", &old);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("meta/info.json") && err.contains("v2.1"),
        "{err}"
    );
    assert!(!root.join("frames").exists(), "nothing written");
}

#[test]
fn damaged_files_fail_naming_the_file_and_keep_nothing_half_written() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    // A data file cut short: its unit fails naming the file; no frames file is committed.
    let cut = edited(tmp.path(), |_| {});
    let data = cut.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
    let out = ingest(&root, "cut", &cut);
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let errors =
        std::fs::read_to_string(root.join("_jobs/ingest/errors.jsonl")).unwrap_or_default();
    assert!(
        text.contains("\"units_failed\": 1") && !out.status.success(),
        "{text}"
    );
    assert!(errors.contains("file-000.parquet"), "{errors}");
    assert!(
        parquet_files(&root.join("frames/dataset=cut")).is_empty(),
        "no frames file for the failed unit"
    );
    std::fs::remove_dir_all(&cut).unwrap();
    // Unreadable metadata: the job does not start, and the message names the file.
    for (rel, what) in [
        ("meta/tasks.parquet", "tasks.parquet"),
        ("meta/info.json", "info.json"),
    ] {
        let dir = edited(tmp.path(), |_| {});
        std::fs::write(dir.join(rel), b"not what it should be").unwrap();
        let out = ingest(&root, "meta", &dir);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(what), "{rel}: {err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// The Arrow schema `file` embeds (`ARROW:schema`, base64), with the IPC type tag of the
/// top-level field `name` turned into `NONE` (0): a flatbuffer that still verifies, which
/// arrow-rs's schema converter would panic on.
fn schema_naming_type_none(file: &Path, name: &str) -> String {
    use arrow::ipc::{root_as_message, Type};
    use base64::Engine;
    let b64 = base64::engine::general_purpose::STANDARD;
    let reader =
        parquet::file::reader::SerializedFileReader::new(std::fs::File::open(file).unwrap())
            .unwrap();
    let encoded = parquet::file::reader::FileReader::metadata(&reader)
        .file_metadata()
        .key_value_metadata()
        .and_then(|kv| kv.iter().find(|e| e.key == "ARROW:schema"))
        .and_then(|e| e.value.clone())
        .expect("the fixture embeds its Arrow schema");
    let bytes = b64.decode(encoded).unwrap();
    let tag_of = |b: &[u8]| -> Option<Type> {
        let message = root_as_message(&b[8..]).ok()?;
        let fields = message.header_as_schema()?.fields()?;
        fields
            .iter()
            .find(|f| f.name() == Some(name))
            .map(|f| f.type_type())
    };
    let tag = tag_of(&bytes).expect("the field is in the schema");
    for at in 8..bytes.len() {
        if bytes[at] != tag.0 {
            continue;
        }
        let mut patched = bytes.clone();
        patched[at] = Type::NONE.0;
        if tag_of(&patched) == Some(Type::NONE) {
            return b64.encode(patched);
        }
    }
    panic!("no byte of the message holds the field's type tag")
}

#[test]
fn a_data_file_whose_embedded_arrow_schema_is_hostile_fails_naming_the_file_and_field() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let dir = edited(tmp.path(), |_| {});
    let data = dir.join("data/chunk-000/file-000.parquet");
    // The same rows, written again with the hostile schema in the footer in place of the
    // writer's own.
    let hostile = schema_naming_type_none(&data, "action");
    let batches: Vec<arrow::record_batch::RecordBatch> =
        parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            std::fs::File::open(&data).unwrap(),
        )
        .unwrap()
        .build()
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    let props = parquet::file::properties::WriterProperties::builder()
        .set_key_value_metadata(Some(vec![parquet::file::metadata::KeyValue::new(
            "ARROW:schema".to_string(),
            hostile,
        )]))
        .build();
    let options = parquet::arrow::arrow_writer::ArrowWriterOptions::new()
        .with_properties(props)
        .with_skip_arrow_metadata(true);
    let mut writer = parquet::arrow::ArrowWriter::try_new_with_options(
        std::fs::File::create(&data).unwrap(),
        batches[0].schema(),
        options,
    )
    .unwrap();
    for b in &batches {
        writer.write(b).unwrap();
    }
    writer.close().unwrap();
    // The input is hostile to arrow-rs itself: its reader panics on this footer. (When a
    // release stops panicking, the check in `store::embedded_schema` may go.)
    let direct = std::panic::catch_unwind(|| {
        parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
            std::fs::File::open(&data).unwrap(),
        )
        .map(|_| ())
    });
    assert!(
        direct.is_err(),
        "arrow-rs reads the hostile footer without panicking"
    );

    let out = ingest(&root, "hostile", &dir);
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        out.status.code(),
        Some(1),
        "a clean failure, not a panic: {text}"
    );
    assert!(!text.contains("panicked"), "{text}");
    let errors =
        std::fs::read_to_string(root.join("_jobs/ingest/errors.jsonl")).unwrap_or_default();
    assert!(
        errors.contains("file-000.parquet")
            && errors.contains("ARROW:schema")
            && errors.contains("field `action`")
            && errors.contains("not an Arrow type"),
        "{errors}"
    );
    assert!(
        parquet_files(&root.join("frames/dataset=hostile")).is_empty(),
        "no frames file for the failed unit"
    );
}
