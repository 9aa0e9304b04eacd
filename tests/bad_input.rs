//! Bad input: each case gives a clear error naming the file, the record/offset and what is
//! wrong; in skip mode the good episodes are still ingested; no partial Parquet is visible.

mod common;

use std::path::{Path, PathBuf};

use bytes::Bytes;
use common::*;
use flowret::sources::example::{decode_example, FeatureKind};
use flowret::sources::tfrecord::{RecordReader, RecordWriter};
use prost::Message;

const VAL: &str = "bridge_dataset-val.tfrecord-00000-of-00001";
const TRAIN: &str = "bridge_dataset-train.tfrecord-00000-of-00001";

/// A writable copy of the real Bridge version folder.
fn bridge_copy(tmp: &Path) -> Option<PathBuf> {
    let src = shared_fixture("bridge_dataset/1.0.0")?;
    let dst = tmp.join("bridge_dataset/1.0.0");
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(&src).unwrap().flatten() {
        let to = dst.join(e.file_name());
        std::fs::copy(e.path(), &to).unwrap();
        let mut p = std::fs::metadata(&to).unwrap().permissions();
        #[allow(clippy::permissions_set_readonly_false)]
        p.set_readonly(false);
        std::fs::set_permissions(&to, p).unwrap();
    }
    Some(dst)
}

fn records(path: &Path) -> Vec<(u64, Bytes)> {
    let data = std::fs::read(path).unwrap();
    let len = data.len() as u64;
    RecordReader::new(&data[..], Some(len))
        .map(|r| r.unwrap())
        .map(|r| (r.offset, r.data))
        .collect()
}

fn write_records(path: &Path, recs: &[Vec<u8>]) {
    let mut w = RecordWriter::new(Vec::new());
    for r in recs {
        w.write_record(r).unwrap();
    }
    std::fs::write(path, w.into_inner().unwrap()).unwrap();
}

fn errors_jsonl(root: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(root.join("_jobs/ingest/errors.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn episodes_of(root: &Path, file: &str) -> usize {
    read_parquet(&root.join(format!("episodes/dataset=b/part-{file}.parquet"))).num_rows()
}

/// Asserts every visible Parquet file reads whole and no staged file is left.
fn assert_no_partial_output(root: &Path) {
    for f in parquet_files(root) {
        read_parquet(&f);
    }
    for f in flowret::store::local_files(root) {
        let name = f.file_name().unwrap().to_string_lossy().to_string();
        assert!(
            !name.contains(".staging-"),
            "staged file left: {}",
            f.display()
        );
    }
}

/// Runs skip mode (exit 0, errors quarantined) and fail mode (non-zero, message on stderr,
/// the broken unit has no output); returns (quarantine lines, fail-mode stderr).
fn both_modes(tmp: &Path, dir: &Path) -> (PathBuf, Vec<serde_json::Value>, String) {
    let root = tmp.join("skip");
    let s = ingest_json(&root, "b", &[], &[dir]);
    assert_eq!(s["units_failed"], 0);
    assert_no_partial_output(&root);
    let errors = errors_jsonl(&root);
    assert!(!errors.is_empty(), "quarantine written");
    let froot = tmp.join("fail");
    let out = run(&[
        "ingest",
        "--root",
        froot.to_str().unwrap(),
        "--dataset",
        "b",
        "--format",
        "rlds",
        "--on-error",
        "fail",
        "--threads",
        "1",
        dir.to_str().unwrap(),
    ]);
    assert!(!out.status.success(), "fail mode exits non-zero");
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        !froot
            .join(format!("frames/dataset=b/part-{VAL}.parquet"))
            .exists(),
        "failed unit left no output"
    );
    assert_no_partial_output(&froot);
    (root, errors, stderr)
}

#[test]
fn truncated_file() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(dir) = bridge_copy(tmp.path()) else {
        return;
    };
    let val = dir.join(VAL);
    let recs = records(&val);
    let (off12, _) = recs[12];
    let data = std::fs::read(&val).unwrap();
    std::fs::write(&val, &data[..off12 as usize + 1000]).unwrap();
    let (root, errors, stderr) = both_modes(tmp.path(), &dir);
    assert_eq!(
        episodes_of(&root, VAL),
        12,
        "the 12 complete episodes before the cut are kept"
    );
    assert_eq!(episodes_of(&root, TRAIN), 25);
    let e = &errors[0];
    assert_eq!(e["file"], val.display().to_string());
    assert_eq!(e["offset"], off12);
    assert!(
        e["reason"].as_str().unwrap().contains("truncated record"),
        "{e}"
    );
    assert!(
        stderr.contains(&val.display().to_string())
            && stderr.contains(&format!("truncated record at offset {off12}")),
        "{stderr}"
    );
}

#[test]
fn flipped_byte_is_a_crc_mismatch_of_one_record() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(dir) = bridge_copy(tmp.path()) else {
        return;
    };
    let val = dir.join(VAL);
    let (off5, _) = records(&val)[5];
    let mut data = std::fs::read(&val).unwrap();
    data[off5 as usize + 12 + 500] ^= 0x40;
    std::fs::write(&val, &data).unwrap();
    let (root, errors, stderr) = both_modes(tmp.path(), &dir);
    assert_eq!(
        episodes_of(&root, VAL),
        24,
        "only the damaged record is lost"
    );
    assert_eq!(
        (errors[0]["record"].as_u64(), errors[0]["offset"].as_u64()),
        (Some(5), Some(off5))
    );
    assert!(errors[0]["reason"]
        .as_str()
        .unwrap()
        .contains("data CRC mismatch"));
    assert!(
        stderr.contains("data CRC mismatch in record 5") && stderr.contains(VAL),
        "{stderr}"
    );
    // The stable ids of the episodes after it do not shift.
    let ep = read_parquet(&root.join(format!("episodes/dataset=b/part-{VAL}.parquet")));
    let ids: Vec<Val> = (0..ep.num_rows())
        .flat_map(|r| values(ep.column_by_name("episode_id").unwrap(), r))
        .collect();
    assert!(
        ids.contains(&Val::S(format!("{VAL}#6"))) && !ids.contains(&Val::S(format!("{VAL}#5")))
    );
}

#[test]
fn garbage_protobuf() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(dir) = bridge_copy(tmp.path()) else {
        return;
    };
    let val = dir.join(VAL);
    let mut recs: Vec<Vec<u8>> = records(&val).into_iter().map(|(_, d)| d.to_vec()).collect();
    // Valid framing and CRCs around bytes that are no Example: field 1 claims 2^21 bytes.
    recs[3] = vec![0x0a, 0x80, 0x80, 0x80, 0x01, 1, 2, 3];
    write_records(&val, &recs);
    let (root, errors, stderr) = both_modes(tmp.path(), &dir);
    assert_eq!(episodes_of(&root, VAL), 24);
    assert_eq!(errors[0]["record"], 3);
    assert!(
        errors[0]["reason"]
            .as_str()
            .unwrap()
            .starts_with("not a tf.train.Example"),
        "{}",
        errors[0]
    );
    assert!(
        stderr.contains("record 3") && stderr.contains("not a tf.train.Example"),
        "{stderr}"
    );
}

#[test]
fn step_field_with_a_disagreeing_length() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(dir) = bridge_copy(tmp.path()) else {
        return;
    };
    let val = dir.join(VAL);
    let mut recs: Vec<Vec<u8>> = records(&val).into_iter().map(|(_, d)| d.to_vec()).collect();
    let mut ex = decode_example(Bytes::from(recs[7].clone())).unwrap();
    let f = ex
        .features
        .as_mut()
        .unwrap()
        .feature
        .get_mut("steps/action")
        .unwrap();
    match f.kind.as_mut().unwrap() {
        FeatureKind::FloatList(l) => l.value.truncate(63), // 9 steps of 7, the others have 10
        other => panic!("{other:?}"),
    }
    recs[7] = ex.encode_to_vec();
    write_records(&val, &recs);
    let (root, errors, stderr) = both_modes(tmp.path(), &dir);
    assert_eq!(episodes_of(&root, VAL), 24);
    let e = &errors[0];
    assert_eq!(
        (e["record"].as_u64(), e["key"].as_str()),
        (Some(7), Some("steps/action"))
    );
    assert!(
        e["reason"].as_str().unwrap().contains("steps/action has 9"),
        "{e}"
    );
    assert!(
        stderr.contains("record 7") && stderr.contains("steps/action has 9"),
        "{stderr}"
    );
}

#[test]
fn missing_or_malformed_features_json() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(dir) = bridge_copy(tmp.path()) else {
        return;
    };
    let features = dir.join("features.json");
    let original = std::fs::read(&features).unwrap();
    for (case, content) in [
        ("missing", None),
        ("malformed", Some(&original[..original.len() / 2])),
        ("wrong", Some(&b"{\"featuresDict\": 3}"[..])),
    ] {
        match content {
            None => std::fs::remove_file(&features).unwrap(),
            Some(c) => std::fs::write(&features, c).unwrap(),
        }
        let root = tmp.path().join(case);
        let out = run(&[
            "ingest",
            "--root",
            root.to_str().unwrap(),
            "--dataset",
            "b",
            "--format",
            "rlds",
            dir.to_str().unwrap(),
        ]);
        assert!(!out.status.success(), "{case}: non-zero exit");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            stderr.contains(&features.display().to_string()),
            "{case}: names the file: {stderr}"
        );
        let what = match case {
            "missing" => "cannot read",
            "malformed" => "malformed JSON",
            _ => "featuresDict has no features",
        };
        assert!(
            stderr.contains(what),
            "{case}: says what is wrong: {stderr}"
        );
        assert!(parquet_files(&root).is_empty(), "{case}: nothing written");
    }
}

#[test]
fn array_record_datasets_are_refused_clearly() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(dir) = bridge_copy(tmp.path()) else {
        return;
    };
    let info = dir.join("dataset_info.json");
    let text = std::fs::read_to_string(&info)
        .unwrap()
        .replace("\"tfrecord\"", "\"array_record\"");
    std::fs::write(&info, text).unwrap();
    let out = run(&[
        "ingest",
        "--root",
        tmp.path().join("r").to_str().unwrap(),
        "--dataset",
        "b",
        "--format",
        "rlds",
        dir.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("array_record") && stderr.contains("dataset_info.json"),
        "{stderr}"
    );
}

#[test]
fn a_missing_metadata_file_is_named_once_with_its_cause_once() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("empty/1.0.0");
    std::fs::create_dir_all(&src).unwrap();
    let root = tmp.path().join("root");
    let out = run(&[
        "ingest",
        "--root",
        root.to_str().unwrap(),
        "--dataset",
        "d",
        "--format",
        "rlds",
        src.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("dataset_info.json"), "{stderr}");
    assert_eq!(stderr.matches("os error 2").count(), 1, "{stderr}");
}
