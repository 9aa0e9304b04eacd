//! `flowret ingest`: source files into `frames/` and `episodes/` Parquet, one job unit per
//! source file (a TFRecord shard).

pub mod hdf5;
pub mod lerobot;

use std::fs::File;
use std::path::{Path, PathBuf};

use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::job::{
    InputFingerprint, JobError, OnError, OutputFile, Quarantined, Stage, Unit, UnitContext,
    UnitFailure, UnitOutcome, UnitSpec,
};
use crate::sources::example::decode_example;
use crate::sources::rlds::{BatchBuilder, DatasetError, EpisodeOrigin, RldsDataset};
use crate::sources::tfds::ShardFile;
use crate::sources::tfrecord::{FramingError, RecordReader};
use crate::store::parquet::{TableWriter, ROW_GROUP_TARGET_BYTES};
use crate::store::{layout, Root};

/// Bumped when ingest's output for the same input changes, so old units are redone.
pub const INGEST_OUTPUT_VERSION: u32 = 1;
/// Stage name, the ledger folder.
pub const STAGE: &str = "ingest";

crate::choice_enum! {
    /// Source formats `flowret ingest` reads.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
    #[serde(rename_all = "lowercase")]
    pub enum SourceFormat {
        /// RLDS / TFDS TFRecord shards (DROID, Bridge-V2, any Open X-Embodiment dataset).
        Rlds = "rlds",
        /// LIBERO `*_demo.hdf5` files (or folders of them).
        Libero = "libero",
        /// robomimic HDF5 files (or folders of them).
        Robomimic = "robomimic",
        /// A LeRobot v3.0 dataset folder (cameras stored as images).
        Lerobot = "lerobot",
    }
}

/// Errors setting up an ingest job.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    LeRobot(#[from] crate::sources::lerobot::LeRobotError),
    /// The name, and what is wrong with it ([`layout::name_problem`]).
    #[error("invalid dataset name {name:?}: it {problem}")]
    DatasetName { name: String, problem: String },
    #[error("{path}: no shard files found (dataset_info.json lists {listed}, none present)")]
    NoShards { path: PathBuf, listed: usize },
    #[error("shard file name {file} appears in two source folders ({a} and {b}); ingest them as separate datasets")]
    DuplicateFile {
        file: String,
        a: PathBuf,
        b: PathBuf,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// One TFRecord shard of the source: a unit of the ingest stage.
pub struct SourceShard {
    source: usize,
    shard: ShardFile,
    path: PathBuf,
}

/// An ingest job over one or more RLDS version folders into one dataset of the root.
pub struct RldsIngest {
    root: Root,
    dataset: String,
    sources: Vec<RldsDataset>,
    shards: Vec<SourceShard>,
    /// Shards the metadata lists that are not on disk (not yet downloaded, say).
    pub missing: Vec<PathBuf>,
}

/// A source file's fingerprint: its size and modification time.
pub(crate) fn fingerprint(path: &Path) -> Result<InputFingerprint, IngestError> {
    let md = std::fs::metadata(path).map_err(|source| IngestError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let modified = md
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map(|d| d.as_nanos().to_string())
        .unwrap_or_default();
    Ok(InputFingerprint {
        path: path.display().to_string(),
        size: md.len(),
        version: modified,
    })
}

impl RldsIngest {
    /// Opens the version folders and lists the shards present.
    pub fn new(
        root: &Root,
        dataset: &str,
        dirs: &[PathBuf],
        mapping: Option<&str>,
    ) -> Result<Self, IngestError> {
        if let Some(problem) = layout::name_problem(dataset) {
            return Err(IngestError::DatasetName {
                name: dataset.to_string(),
                problem,
            });
        }
        let mut sources = Vec::new();
        let mut shards: Vec<SourceShard> = Vec::new();
        let mut missing = Vec::new();
        for dir in dirs {
            let src = RldsDataset::open(dir, mapping)?;
            let listed = src.info.shard_files();
            let mut present = 0;
            for shard in listed.iter().cloned() {
                let path = dir.join(&shard.file_name);
                if !path.is_file() {
                    missing.push(path);
                    continue;
                }
                if let Some(other) = shards.iter().find(|s| s.shard.file_name == shard.file_name) {
                    return Err(IngestError::DuplicateFile {
                        file: shard.file_name.clone(),
                        a: other.path.clone(),
                        b: path,
                    });
                }
                present += 1;
                shards.push(SourceShard {
                    source: sources.len(),
                    shard,
                    path,
                });
            }
            if present == 0 {
                return Err(IngestError::NoShards {
                    path: dir.clone(),
                    listed: listed.len(),
                });
            }
            sources.push(src);
        }
        shards.sort_by(|a, b| a.shard.file_name.cmp(&b.shard.file_name));
        Ok(RldsIngest {
            root: root.clone(),
            dataset: dataset.to_string(),
            sources,
            shards,
            missing,
        })
    }

    fn unit_id(&self, shard: &ShardFile) -> String {
        format!("{}/{}", self.dataset, shard.file_name)
    }

    fn config_hash(&self, s: &SourceShard) -> String {
        let src = &self.sources[s.source];
        let config = serde_json::json!({
            "ingest_output_version": INGEST_OUTPUT_VERSION,
            "schema_version": crate::schema::SCHEMA_VERSION,
            "dataset": self.dataset,
            "split": s.shard.split,
            "features_sha256": src.features_sha256,
            "mapping": src.mapping,
        });
        hex::encode(Sha256::digest(config.to_string().as_bytes()))
    }

    fn ingest_shard(&self, s: &SourceShard, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        let src = &self.sources[s.source];
        let path_s = s.path.display().to_string();
        let fail = |e: String| UnitFailure::failed(e);
        let file = File::open(&s.path).map_err(|e| fail(format!("{path_s}: cannot open: {e}")))?;
        let len = file
            .metadata()
            .map_err(|e| fail(format!("{path_s}: {e}")))?
            .len();
        // Unbuffered on purpose: the reader asks for each record's payload in one read, straight
        // into the buffer the episode is decoded from, so a buffer in between would only copy.
        let reader = RecordReader::new(file, Some(len));

        let frames_rel = layout::table_part(layout::FRAMES, &self.dataset, &s.shard.file_name);
        let episodes_rel = layout::table_part(layout::EPISODES, &self.dataset, &s.shard.file_name);
        let mut frames = TableWriter::create(&self.root, &frames_rel, &src.layout.frames_schema)
            .map_err(|e| fail(e.to_string()))?;
        let mut episodes =
            TableWriter::create(&self.root, &episodes_rel, &src.layout.episodes_schema)
                .map_err(|e| fail(e.to_string()))?;
        let mut builder = BatchBuilder::new(src.layout.clone());
        let mut quarantined: Vec<Quarantined> = Vec::new();
        let mut quarantine = |q: Quarantined| -> Result<(), UnitFailure> {
            match ctx.on_error {
                OnError::Fail => Err(UnitFailure::failed(q.to_string())),
                OnError::Skip => {
                    quarantined.push(q);
                    Ok(())
                }
            }
        };
        let mut records_seen: u64 = 0;
        let mut flush = |builder: &mut BatchBuilder| -> Result<(), UnitFailure> {
            let (f, e) = builder.take();
            frames
                .write_row_group(&f)
                .map_err(|e| fail(e.to_string()))?;
            episodes
                .write_row_group(&e)
                .map_err(|e| fail(e.to_string()))?;
            Ok(())
        };
        for item in reader {
            if ctx.aborted() {
                return Err(UnitFailure::Aborted);
            }
            let record = match item {
                Ok(r) => r,
                Err(e) => {
                    let record = match &e {
                        FramingError::DataCrc { index, .. } => Some(*index),
                        _ => None,
                    };
                    if e.is_recoverable() {
                        records_seen += 1;
                    }
                    let reason = if e.is_recoverable() {
                        e.to_string()
                    } else {
                        format!("{e}; the rest of the file cannot be read")
                    };
                    quarantine(Quarantined {
                        file: path_s.clone(),
                        offset: Some(e.offset()),
                        record,
                        key: None,
                        reason,
                    })?;
                    continue;
                }
            };
            records_seen += 1;
            let origin = EpisodeOrigin {
                split: &s.shard.split,
                source_file: &s.shard.file_name,
                record: record.index,
                offset: record.offset,
            };
            let encoded_len = record.data.len();
            let q = |key: Option<String>, reason: String| Quarantined {
                file: path_s.clone(),
                offset: Some(record.offset),
                record: Some(record.index),
                key,
                reason,
            };
            match decode_example(record.data) {
                Err(e) => quarantine(q(None, format!("not a tf.train.Example: {e}")))?,
                Ok(example) => match builder.push_episode(&example, &origin, encoded_len) {
                    Ok(steps) => ctx.add_rows(steps as u64),
                    Err(e) => quarantine(q(e.key().map(str::to_string), e.to_string()))?,
                },
            }
            if builder.approx_bytes() >= ROW_GROUP_TARGET_BYTES {
                flush(&mut builder)?;
            }
        }
        if let Some(expected) = s.shard.expected_episodes {
            if records_seen != expected {
                quarantine(Quarantined {
                    file: path_s.clone(),
                    offset: None,
                    record: None,
                    key: None,
                    reason: format!("dataset_info.json lists {expected} episodes in this shard, the file holds {records_seen} records"),
                })?;
            }
        }
        if builder.frame_rows() > 0 || builder.approx_bytes() > 0 {
            flush(&mut builder)?;
        }
        if ctx.aborted() {
            return Err(UnitFailure::Aborted);
        }
        commit_tables(frames, episodes, quarantined)
    }
}

/// Commits a unit's frames file, then its episodes file, and reports both; the unit's rows
/// are its frames.
pub(crate) fn commit_tables(
    frames: TableWriter,
    episodes: TableWriter,
    quarantined: Vec<Quarantined>,
) -> Result<UnitOutcome, UnitFailure> {
    let mut outputs = Vec::with_capacity(2);
    for w in [frames, episodes] {
        let path = w.rel().to_string();
        let (rows, bytes) = w.commit().map_err(UnitFailure::failed)?;
        outputs.push(OutputFile { path, rows, bytes });
    }
    Ok(UnitOutcome {
        rows: outputs[0].rows,
        outputs,
        quarantined,
    })
}

impl Stage for RldsIngest {
    type Work<'a> = &'a SourceShard;

    fn name(&self) -> &str {
        STAGE
    }

    fn scope(&self) -> String {
        self.dataset.clone()
    }

    fn units(&self) -> Result<Vec<Unit<&SourceShard>>, JobError> {
        let mut units = Vec::new();
        for s in &self.shards {
            let fp = fingerprint(&s.path).map_err(|e| JobError::Plan(e.to_string()))?;
            units.push(Unit {
                work: s,
                spec: UnitSpec {
                    id: self.unit_id(&s.shard),
                    inputs: vec![fp],
                    config_hash: self.config_hash(s),
                },
            });
        }
        Ok(units)
    }

    fn run_unit(&self, s: &&SourceShard, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        self.ingest_shard(s, ctx)
    }
}
