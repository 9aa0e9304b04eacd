//! `flowret ingest --format lerobot`: a LeRobot v3.0 dataset folder into `frames/` and
//! `episodes/`, one job unit per data file, through the same engine, schemas and quarantine as
//! the other sources ([`crate::sources::lerobot`] maps the columns).

use std::path::PathBuf;

use arrow::record_batch::RecordBatch;
use sha2::{Digest, Sha256};

use super::{commit_tables, fingerprint, IngestError, INGEST_OUTPUT_VERSION, STAGE};
use crate::job::{JobError, Stage, Unit, UnitContext, UnitFailure, UnitOutcome, UnitSpec};
use crate::sources::lerobot::{LeRobotDataset, MAPPING};
use crate::store::parquet::{TableWriter, ROW_GROUP_TARGET_BYTES};
use crate::store::{layout, Root};

/// An ingest job over one LeRobot dataset folder into one dataset of the root.
pub struct LeRobotIngest {
    root: Root,
    dataset: String,
    source: LeRobotDataset,
}

impl LeRobotIngest {
    /// Reads the dataset's metadata (refusing another major version or video cameras).
    pub fn new(root: &Root, dataset: &str, paths: &[PathBuf]) -> Result<Self, IngestError> {
        if let Some(problem) = layout::name_problem(dataset) {
            return Err(IngestError::DatasetName {
                name: dataset.to_string(),
                problem,
            });
        }
        let [dir] = paths else {
            return Err(IngestError::LeRobot(
                crate::sources::lerobot::LeRobotError::Bad {
                    path: paths.first().cloned().unwrap_or_default(),
                    message: format!(
                        "--format lerobot takes one dataset folder, not {}; ingest each into its own dataset",
                        paths.len()
                    ),
                },
            ));
        };
        Ok(LeRobotIngest {
            root: root.clone(),
            dataset: dataset.to_string(),
            source: LeRobotDataset::open(dir)?,
        })
    }

    fn unit_id(&self, rel: &str) -> String {
        format!("{}/{}", self.dataset, part_name(rel))
    }

    fn ingest_file(&self, rel: &str, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        let fail = |e: String| UnitFailure::failed(e);
        let episodes = self
            .source
            .read_data_file(rel)
            .map_err(|e| fail(e.to_string()))?;
        if episodes.is_empty() {
            return Err(fail(format!(
                "{}: no rows",
                self.source.dir.join(rel).display()
            )));
        }
        let name = part_name(rel);
        let frames_rel = layout::table_part(layout::FRAMES, &self.dataset, &name);
        let episodes_rel = layout::table_part(layout::EPISODES, &self.dataset, &name);
        let mut fw = TableWriter::create(&self.root, &frames_rel, &episodes[0].0.schema())
            .map_err(|e| fail(e.to_string()))?;
        let mut ew = TableWriter::create(&self.root, &episodes_rel, &episodes[0].1.schema())
            .map_err(|e| fail(e.to_string()))?;
        let mut pending: Vec<RecordBatch> = Vec::new();
        let mut pending_bytes = 0usize;
        let mut episode_rows = Vec::new();
        for (f, e) in episodes {
            if ctx.aborted() {
                return Err(UnitFailure::Aborted);
            }
            if f.schema().fields() != fw.schema().fields() {
                return Err(fail(format!(
                    "{}: episode {:?} has other columns than the file's first episode",
                    self.source.dir.join(rel).display(),
                    e.column(1)
                )));
            }
            ctx.add_rows(f.num_rows() as u64);
            pending_bytes += f.get_array_memory_size();
            pending.push(f);
            episode_rows.push(e);
            if pending_bytes >= ROW_GROUP_TARGET_BYTES {
                write_group(&mut fw, &mut pending)?;
                pending_bytes = 0;
            }
        }
        write_group(&mut fw, &mut pending)?;
        write_group(&mut ew, &mut episode_rows)?;
        commit_tables(fw, ew, vec![])
    }
}

/// The unit and part name of a data file: `data/chunk-000/file-001.parquet` ->
/// `chunk-000-file-001`.
fn part_name(rel: &str) -> String {
    rel.trim_start_matches("data/")
        .trim_end_matches(".parquet")
        .replace('/', "-")
}

fn write_group(w: &mut TableWriter, pending: &mut Vec<RecordBatch>) -> Result<(), UnitFailure> {
    if pending.is_empty() {
        return Ok(());
    }
    let batches = std::mem::take(pending);
    let b = arrow::compute::concat_batches(&batches[0].schema(), &batches)
        .map_err(UnitFailure::failed)?;
    w.write_row_group(&b).map_err(UnitFailure::failed)
}

impl Stage for LeRobotIngest {
    type Work<'a> = &'a String;

    fn name(&self) -> &str {
        STAGE
    }

    fn scope(&self) -> String {
        self.dataset.clone()
    }

    fn units(&self) -> Result<Vec<Unit<&String>>, JobError> {
        let config = serde_json::json!({
            "ingest_output_version": INGEST_OUTPUT_VERSION,
            "schema_version": crate::schema::SCHEMA_VERSION,
            "dataset": self.dataset,
            "mapping": MAPPING,
        });
        let config_hash = hex::encode(Sha256::digest(config.to_string().as_bytes()));
        // The metadata files shape every unit's rows (tasks, splits, lengths): part of each
        // unit's inputs, so a changed meta/ folder redoes the units.
        let mut meta = Vec::new();
        for rel in ["meta/info.json", "meta/tasks.parquet"] {
            meta.push(
                fingerprint(&self.source.dir.join(rel))
                    .map_err(|e| JobError::Plan(e.to_string()))?,
            );
        }
        let mut units = Vec::new();
        for rel in &self.source.data_files {
            let mut inputs = vec![fingerprint(&self.source.dir.join(rel))
                .map_err(|e| JobError::Plan(e.to_string()))?];
            inputs.extend(meta.iter().cloned());
            units.push(Unit {
                work: rel,
                spec: UnitSpec {
                    id: self.unit_id(rel),
                    inputs,
                    config_hash: config_hash.clone(),
                },
            });
        }
        units.sort_by(|a, b| a.spec.id.cmp(&b.spec.id));
        Ok(units)
    }

    fn run_unit(&self, rel: &&String, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        self.ingest_file(rel, ctx)
    }
}
