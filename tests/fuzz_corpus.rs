//! The fuzz targets ([`flowret::fuzz`]) under stable `cargo test`: every target runs on its
//! seeds (files real writers wrote: the repository's fixtures, `../shared/fixtures` read in
//! place, and what flowret's own stages write), on every input a fuzz run saved under
//! `fuzz/corpus/<target>/`, and on every regression input under `fuzz/regressions/<target>/`
//! (an input a fuzz run once crashed on, kept after the fix). A panic here is a parser bug.
//!
//! With `FLOWRET_FUZZ_SEED_DIR=DIR` the seeds are also written to `DIR/<target>/`, the
//! starting corpus `scripts/fuzz.sh` hands to libFuzzer.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use common::*;
use flowret::sources::tfrecord::RecordReader;

/// Records taken from each shard as `rlds_example` seeds.
const RECORDS_PER_SHARD: usize = 2;

/// Values bound as SQL literals: quotes, statement ends, comments, NUL, the binding's own
/// marker, non-ASCII text, and a long name.
fn sql_seeds() -> Vec<Vec<u8>> {
    let long = "x".repeat(4096);
    [
        "peg_target",
        "o'brien",
        "'; DROP TABLE frames; --",
        "\\'",
        "''",
        "a\0b",
        "-- comment",
        "/* open",
        "{{v}}",
        "$$dollar$$",
        "\"double\"",
        "ünïcødé 数据",
        long.as_str(),
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect()
}

/// The TFRecord shards of a TFDS version folder.
fn shards_in(dir: &Path) -> Vec<PathBuf> {
    flowret::store::local_files(dir)
        .into_iter()
        .filter(|p| p.to_string_lossy().contains(".tfrecord"))
        .collect()
}

/// A TFDS version folder's `features.json`, a NUL byte, and its `dataset_info.json`: the
/// `tfds_metadata` target's input.
fn metadata_pair(dir: &Path) -> Vec<u8> {
    let mut out = std::fs::read(dir.join("features.json")).unwrap();
    out.push(0);
    out.extend(std::fs::read(dir.join("dataset_info.json")).unwrap());
    out
}

/// Every target's seeds, by target name: `(seed name, bytes)`.
fn seeds(work: &Path) -> BTreeMap<&'static str, Vec<(String, Vec<u8>)>> {
    let mut seeds: BTreeMap<&'static str, Vec<(String, Vec<u8>)>> = BTreeMap::new();
    let mut add = |target: &'static str, name: String, bytes: Vec<u8>| {
        seeds.entry(target).or_default().push((name, bytes));
    };

    // TFDS version folders: DROID's (the repository's fixtures, written by TFDS), Bridge's
    // (../shared/fixtures), and peg world's as `flowret demo-data` writes it at the 32 px the
    // `rlds_example` target decodes against.
    let demo = work.join("demo");
    run_ok(&[
        "demo-data",
        "--out",
        demo.to_str().unwrap(),
        "--target",
        "1",
        "--useful",
        "1",
        "--adversarial",
        "1",
        "--size",
        "32",
    ]);
    let mut folders = vec![
        data_fixture("droid/1.0.0"),
        data_fixture("droid/1.0.1"),
        demo.join("peg_world_target/1.0.0"),
    ];
    folders.extend(shared_fixture("bridge_dataset/1.0.0"));
    for dir in &folders {
        let label = dir.display().to_string().replace('/', "_");
        add("tfds_metadata", label.clone(), metadata_pair(dir));
        for shard in shards_in(dir) {
            let bytes = std::fs::read(&shard).unwrap();
            let name = shard.file_name().unwrap().to_string_lossy().to_string();
            let len = bytes.len() as u64;
            for record in RecordReader::new(&bytes[..], Some(len)).take(RECORDS_PER_SHARD) {
                let record = record.unwrap();
                add(
                    "rlds_example",
                    format!("{name}-record-{}", record.index),
                    record.data.to_vec(),
                );
            }
            add("tfrecord", name, bytes);
        }
    }

    // HDF5 files h5py wrote: LIBERO and robomimic layouts, and the broken ones.
    for f in flowret::store::local_files(&data_fixture("hdf5")) {
        if f.extension().is_some_and(|x| x == "hdf5") {
            let name = f.file_name().unwrap().to_string_lossy().to_string();
            add("hdf5", name, std::fs::read(&f).unwrap());
        }
    }

    // Vector Parquet files: the flows table flowret's flow stage writes as f32 lists, and the
    // LeRobot fixture's data files (written by lerobot).
    let root = work.join("root");
    let src = work.join("synth");
    synth_rlds(&src, 1, 2, 12, 3);
    ingest_json(&root, "synth", &[], &[&src]);
    run_ok(&[
        "flow",
        "--root",
        root.to_str().unwrap(),
        "--size",
        "16",
        "--k",
        "2",
        "--store-pool",
        "1",
        "--precision",
        "f32",
    ]);
    let mut vector_files = parquet_files(&root.join("flows"));
    vector_files.extend(parquet_files(&data_fixture("lerobot")));
    for f in vector_files {
        let name = f.file_name().unwrap().to_string_lossy().to_string();
        add("parquet_vectors", name, std::fs::read(&f).unwrap());
    }

    // The shipped pipeline files.
    for f in flowret::store::local_files(&Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines")) {
        if f.extension().is_some_and(|x| x == "toml") {
            let name = f.file_name().unwrap().to_string_lossy().to_string();
            add("pipeline", name, std::fs::read(&f).unwrap());
        }
    }

    for (i, s) in sql_seeds().into_iter().enumerate() {
        add("sql_binding", format!("value-{i}"), s);
    }
    seeds
}

#[test]
fn every_target_runs_its_seeds_saved_corpus_and_regressions() {
    let tmp = tempfile::tempdir().unwrap();
    let seeds = seeds(tmp.path());
    let seed_dir = std::env::var_os("FLOWRET_FUZZ_SEED_DIR").map(PathBuf::from);
    let fuzz_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    for target in flowret::fuzz::TARGETS {
        let own = seeds.get(target.name).map(Vec::as_slice).unwrap_or(&[]);
        assert!(!own.is_empty(), "target {} has no seeds", target.name);
        if let Some(dir) = &seed_dir {
            let dir = dir.join(target.name);
            std::fs::create_dir_all(&dir).unwrap();
            for (name, bytes) in own {
                std::fs::write(dir.join(format!("seed-{name}")), bytes).unwrap();
            }
        }
        for (_, bytes) in own {
            (target.run)(bytes);
        }
        let mut saved = 0;
        for sub in ["corpus", "regressions"] {
            for f in flowret::store::local_files(&fuzz_dir.join(sub).join(target.name)) {
                let bytes = std::fs::read(&f).unwrap();
                eprintln!("{}: {}", target.name, f.display());
                (target.run)(&bytes);
                saved += 1;
            }
        }
        eprintln!(
            "{}: {} seeds and {saved} saved inputs ran",
            target.name,
            own.len()
        );
    }
}
