//! Seeded corruption of real shards, run through the real binary: bytes flipped, cut short or
//! overwritten in the TFRecord framing; record payloads mutated and re-framed with valid CRCs,
//! so the garbage reaches the `tf.train.Example` and step decoders; `features.json` shapes and
//! dtypes rewritten. Every run must end in a result or a clear error (exit code, no panic, no
//! abort or kill by a signal, within a time and an address-space limit), the error naming the
//! shard, and what is visible under the root must read whole. `tests/bad_input.rs` checks each
//! class's exact message; this sweep looks for the inputs nobody wrote a case for.

mod common;

use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use flowret::sources::tfrecord::{RecordReader, RecordWriter};

/// Mutated inputs per class: a fixed seed set, or `FLOWRET_HOSTILE_SEEDS` of them (the long
/// form: `FLOWRET_HOSTILE_SEEDS=1000 cargo test --test hostile_bytes`).
fn seeds() -> u64 {
    std::env::var("FLOWRET_HOSTILE_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(8)
}
/// Address space each run may map: far above what ingesting the 400 KB fixture needs, far
/// below what an allocation sized by an unchecked length field would ask for.
const ADDRESS_SPACE_KIB: u64 = 8 << 20;
/// A run that takes longer is a hang.
const RUN_LIMIT: Duration = Duration::from_secs(120);

const SHARD: &str = "r2d2_faceblur-train.tfrecord-00001-of-00002";

/// SplitMix64: the sweep's inputs depend on the seed alone.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// A copy of the DROID fixture in `dir`.
fn fixture_copy(dir: &Path) -> PathBuf {
    let src = data_fixture("droid/1.0.0");
    std::fs::create_dir_all(dir).unwrap();
    for e in std::fs::read_dir(&src).unwrap().flatten() {
        std::fs::copy(e.path(), dir.join(e.file_name())).unwrap();
    }
    dir.to_path_buf()
}

/// Runs `flowret ingest` of `data` into `root` under the limits; returns its exit code and
/// stderr. Panics (fails the test) on a signal, a panic message or a hang.
fn ingest_limited(root: &Path, format: &str, data: &Path, what: &str) -> (i32, String) {
    let exe = env!("CARGO_BIN_EXE_flowret");
    let mut child = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "ulimit -v {ADDRESS_SPACE_KIB} && exec \"$0\" \"$@\""
        ))
        .arg(exe)
        .args(["ingest", "--root", root.to_str().unwrap(), "--dataset", "d"])
        .args(["--format", format, "--json", data.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if started.elapsed() > RUN_LIMIT {
            let _ = child.kill();
            panic!("{what}: no result within {RUN_LIMIT:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
    assert!(
        status.signal().is_none(),
        "{what}: killed by signal {:?}: {stderr}",
        status.signal()
    );
    assert!(!stderr.contains("panicked"), "{what}: {stderr}");
    for f in parquet_files(root) {
        read_parquet(&f);
    }
    (status.code().unwrap_or(-1), stderr)
}

/// The number of errors quarantined under `root`, each of which must name its shard.
fn check_quarantine(root: &Path, what: &str) -> usize {
    let errors =
        std::fs::read_to_string(root.join("_jobs/ingest/errors.jsonl")).unwrap_or_default();
    for line in errors.lines() {
        assert!(
            line.contains("tfrecord"),
            "{what}: a quarantined error names no shard: {line}"
        );
    }
    errors.lines().count()
}

#[test]
fn corrupted_framing_payloads_and_metadata_end_in_results_or_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let original = std::fs::read(data_fixture("droid/1.0.0").join(SHARD)).unwrap();
    let records: Vec<Vec<u8>> = RecordReader::new(&original[..], Some(original.len() as u64))
        .map(|r| r.unwrap().data.to_vec())
        .collect();
    let features = std::fs::read_to_string(data_fixture("droid/1.0.0/features.json")).unwrap();
    let seeds = seeds();
    let (mut runs, mut refused) = (0, std::collections::BTreeMap::<&str, usize>::new());
    for seed in 0..seeds {
        let mut rng = Rng(seed);
        // 1. The framing: flipped bytes, a cut, a run of 0xFF (a huge length or CRC).
        let mut bytes = original.clone();
        for _ in 0..1 + rng.below(4) {
            let at = rng.below(bytes.len());
            bytes[at] ^= 1 << rng.below(8);
        }
        let at = rng.below(bytes.len() - 8);
        bytes[at..at + 8].fill(0xff);
        bytes.truncate(bytes.len() - rng.below(bytes.len() / 4));
        // 2. One record's payload mutated, the file re-framed with valid CRCs.
        let mut recs = records.clone();
        let r = rng.below(recs.len());
        let rec = &mut recs[r];
        match seed % 3 {
            0 => {
                for _ in 0..1 + rng.below(16) {
                    let at = rng.below(rec.len());
                    rec[at] = rng.next() as u8;
                }
            }
            1 => {
                let keep = rng.below(rec.len());
                rec.truncate(keep);
            }
            _ => {
                // A varint length prefix somewhere set to its maximum.
                let at = rng.below(rec.len() - 10);
                rec[at..at + 9].fill(0xff);
                rec[at + 9] = 0x01;
            }
        }
        let mut w = RecordWriter::new(Vec::new());
        for rec in &recs {
            w.write_record(rec).unwrap();
        }
        let reframed = w.into_inner().unwrap();
        // 3. features.json: one dimension (a quoted number, as TFDS writes them) made huge,
        // negative, past u32 or zero, or one dtype changed.
        let b = features.as_bytes();
        let dims: Vec<(usize, usize)> = (1..b.len())
            .filter(|&i| b[i - 1] == b'"' && b[i].is_ascii_digit())
            .filter_map(|i| {
                let end = i + features[i..].find(|c: char| !c.is_ascii_digit())?;
                (b[end] == b'"').then_some((i, end))
            })
            .collect();
        assert!(!dims.is_empty(), "features.json has dimensions");
        let (at, end) = dims[rng.below(dims.len())];
        let replacement = ["99999999999999", "-1", "4294967297", "0"][rng.below(4)];
        let mut meta = format!("{}{replacement}{}", &features[..at], &features[end..]);
        if seed % 2 == 1 {
            meta = meta.replacen("\"float64\"", "\"complex128\"", 1);
        }

        for (class, shard, features_json) in [
            ("framing", &bytes, None),
            ("payload", &reframed, None),
            ("features.json", &original, Some(&meta)),
        ] {
            let what = format!("seed {seed}, {class}");
            let dir = fixture_copy(&tmp.path().join(format!("in-{seed}-{class}")));
            std::fs::write(dir.join(SHARD), shard).unwrap();
            if let Some(m) = features_json {
                std::fs::write(dir.join("features.json"), m).unwrap();
            }
            let root = tmp.path().join(format!("root-{seed}-{class}"));
            let (code, stderr) = ingest_limited(&root, "rlds", &dir, &what);
            if code != 0 {
                assert!(
                    stderr.contains("tfrecord")
                        || stderr.contains("features.json")
                        || stderr.contains("dataset_info.json"),
                    "{what}: the error names no file: {stderr}"
                );
            }
            let q = check_quarantine(&root, &what);
            if q > 0 || code != 0 {
                *refused.entry(class).or_default() += 1;
            }
            runs += 1;
        }
    }
    assert_eq!(runs, 3 * seeds);
    // The mutations reach the checks: most corrupted framings and metadata are refused, not
    // read as if nothing were wrong. Most of a DROID record is JPEG bytes, which are stored as
    // the source wrote them (not decoded at ingest), so a re-framed payload is refused only
    // where the mutation breaks the protobuf or the steps (the truncated records at least).
    eprintln!("refused of {seeds} per class: {refused:?}");
    for class in ["framing", "features.json"] {
        assert!(
            refused.get(class).copied().unwrap_or(0) * 2 >= seeds as usize,
            "{class}: {refused:?}"
        );
    }
    assert!(
        refused.get("payload").copied().unwrap_or(0) >= 1,
        "{refused:?}"
    );
}

/// Bytes of the LIBERO fixture (written by h5py) flipped where HDF5 keeps its structure (the
/// superblock, object headers and B-tree nodes of the first pages) and overwritten at random
/// further on: read through the HDF5 library, each run ends in rows or an error naming the
/// file.
#[test]
fn corrupted_hdf5_files_end_in_results_or_clear_errors() {
    const FILE: &str = "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5";
    /// Where the structure of a small h5py file lies: its first pages.
    const STRUCTURE_BYTES: usize = 16 << 10;
    let tmp = tempfile::tempdir().unwrap();
    let original = std::fs::read(data_fixture("hdf5/libero").join(FILE)).unwrap();
    let seeds = seeds();
    let mut refused = 0;
    for seed in 0..seeds {
        let mut rng = Rng(seed ^ 0x4844_4635);
        let mut bytes = original.clone();
        for _ in 0..1 + rng.below(6) {
            let at = rng.below(STRUCTURE_BYTES.min(bytes.len()));
            bytes[at] ^= 1 << rng.below(8);
        }
        let at = rng.below(bytes.len() - 8);
        bytes[at..at + 8].copy_from_slice(&rng.next().to_le_bytes());
        let dir = tmp.path().join(format!("in-{seed}"));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(FILE), &bytes).unwrap();
        let root = tmp.path().join(format!("root-{seed}"));
        let what = format!("seed {seed}, hdf5");
        let (code, stderr) = ingest_limited(&root, "libero", &dir.join(FILE), &what);
        if code != 0 {
            assert!(
                stderr.contains(FILE),
                "{what}: the error names no file: {stderr}"
            );
        }
        let errors =
            std::fs::read_to_string(root.join("_jobs/ingest/errors.jsonl")).unwrap_or_default();
        for line in errors.lines() {
            assert!(
                line.contains(FILE),
                "{what}: a quarantined error names no file: {line}"
            );
        }
        if code != 0 || !errors.is_empty() {
            refused += 1;
        }
    }
    eprintln!("hdf5: refused {refused} of {seeds}");
    assert!(refused >= 1, "the corruptions reach the reader's checks");
}
