//! `flowret ingest --format libero|robomimic`: HDF5 files into `frames/` and `episodes/`, one
//! job unit per file, through the same engine, schemas and quarantine as RLDS ingest.

use std::path::{Path, PathBuf};

use arrow::record_batch::RecordBatch;
use sha2::{Digest, Sha256};

use super::{commit_tables, fingerprint, IngestError, INGEST_OUTPUT_VERSION, STAGE};
use crate::job::{
    JobError, OnError, Quarantined, Stage, Unit, UnitContext, UnitFailure, UnitOutcome, UnitSpec,
};
use crate::sources::hdf5::{self, Hdf5Layout, Hdf5Mapping, Hdf5Source};
use crate::store::parquet::{TableWriter, ROW_GROUP_TARGET_BYTES};
use crate::store::{layout, Root};

/// An ingest job over HDF5 files (or folders of them) into one dataset.
pub struct Hdf5Ingest {
    root: Root,
    dataset: String,
    mapping: Hdf5Mapping,
    files: Vec<PathBuf>,
}

/// The HDF5 files named: files as given, folders searched (not recursively) for `*.hdf5`.
fn list_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>, IngestError> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let rd = std::fs::read_dir(p).map_err(|source| IngestError::Io {
                path: p.clone(),
                source,
            })?;
            let mut found: Vec<PathBuf> = rd
                .flatten()
                .map(|e| e.path())
                .filter(|f| f.extension().is_some_and(|x| x == "hdf5" || x == "h5"))
                .collect();
            found.sort();
            if found.is_empty() {
                return Err(IngestError::NoShards {
                    path: p.clone(),
                    listed: 0,
                });
            }
            out.extend(found);
        } else {
            // A missing file fails its unit with the OS's message, like any unreadable input.
            out.push(p.clone());
        }
    }
    for (i, a) in out.iter().enumerate() {
        if let Some(b) = out[i + 1..].iter().find(|b| b.file_name() == a.file_name()) {
            return Err(IngestError::DuplicateFile {
                file: a.file_name().unwrap_or_default().to_string_lossy().into(),
                a: a.clone(),
                b: b.clone(),
            });
        }
    }
    Ok(out)
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default()
}

impl Hdf5Ingest {
    /// Lists the files of the job.
    pub fn new(
        root: &Root,
        dataset: &str,
        layout: Hdf5Layout,
        flip_images: bool,
        paths: &[PathBuf],
    ) -> Result<Self, IngestError> {
        if let Some(problem) = layout::name_problem(dataset) {
            return Err(IngestError::DatasetName {
                name: dataset.to_string(),
                problem,
            });
        }
        Ok(Hdf5Ingest {
            root: root.clone(),
            dataset: dataset.into(),
            mapping: Hdf5Mapping {
                layout,
                flip_images,
            },
            files: list_files(paths)?,
        })
    }

    fn unit_id(&self, f: &Path) -> String {
        format!("{}/{}", self.dataset, file_name(f))
    }

    fn ingest_file(&self, path: &Path, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        let fail = |e: String| UnitFailure::failed(e);
        let src = Hdf5Source::open(path).map_err(|e| fail(e.to_string()))?;
        let language = hdf5::language_of(&src, self.mapping.layout);
        let name = file_name(path);
        let frames_rel = layout::table_part(layout::FRAMES, &self.dataset, &name);
        let episodes_rel = layout::table_part(layout::EPISODES, &self.dataset, &name);
        let path_s = path.display().to_string();
        let mut quarantined = Vec::new();
        let mut writers: Option<(TableWriter, TableWriter)> = None;
        let mut pending: Vec<(RecordBatch, RecordBatch)> = Vec::new();
        let mut pending_bytes = 0usize;
        let mut rows = 0u64;
        let flush = |writers: &mut Option<(TableWriter, TableWriter)>,
                     pending: &mut Vec<(RecordBatch, RecordBatch)>|
         -> Result<(), UnitFailure> {
            let Some((fw, ew)) = writers.as_mut() else {
                return Ok(());
            };
            if pending.is_empty() {
                return Ok(());
            }
            let (f, e): (Vec<RecordBatch>, Vec<RecordBatch>) =
                std::mem::take(pending).into_iter().unzip();
            let f =
                arrow::compute::concat_batches(&f[0].schema(), &f).map_err(UnitFailure::failed)?;
            let e =
                arrow::compute::concat_batches(&e[0].schema(), &e).map_err(UnitFailure::failed)?;
            fw.write_row_group(&f).map_err(UnitFailure::failed)?;
            ew.write_row_group(&e).map_err(UnitFailure::failed)?;
            Ok(())
        };
        for (index, demo_name) in &src.demos {
            if ctx.aborted() {
                return Err(UnitFailure::Aborted);
            }
            let built = src
                .read_demo(*index, demo_name)
                .and_then(|d| hdf5::demo_batches(&src, &d, &self.mapping, language.as_deref()));
            let built = built.and_then(|(f, e)| match &writers {
                Some((fw, ew))
                    if !hdf5::same_columns(&fw.schema(), &f.schema())
                        || !hdf5::same_columns(&ew.schema(), &e.schema()) =>
                {
                    Err(hdf5::DemoError::Layout(format!(
                        "{demo_name} vs the file's first demo"
                    )))
                }
                _ => Ok((f, e)),
            });
            match built {
                Err(e) => {
                    let q = Quarantined {
                        file: path_s.clone(),
                        offset: None,
                        record: Some(*index),
                        key: e.dataset().map(str::to_string),
                        reason: format!("data/{demo_name}: {e}"),
                    };
                    match ctx.on_error {
                        OnError::Fail => return Err(fail(q.to_string())),
                        OnError::Skip => quarantined.push(q),
                    }
                }
                Ok((f, e)) => {
                    if writers.is_none() {
                        let fw = TableWriter::create(&self.root, &frames_rel, &f.schema())
                            .map_err(|e| fail(e.to_string()))?;
                        let ew = TableWriter::create(&self.root, &episodes_rel, &e.schema())
                            .map_err(|e| fail(e.to_string()))?;
                        writers = Some((fw, ew));
                    }
                    rows += f.num_rows() as u64;
                    ctx.add_rows(f.num_rows() as u64);
                    pending_bytes += f.get_array_memory_size();
                    pending.push((f, e));
                    if pending_bytes >= ROW_GROUP_TARGET_BYTES {
                        flush(&mut writers, &mut pending)?;
                        pending_bytes = 0;
                    }
                }
            }
        }
        flush(&mut writers, &mut pending)?;
        let Some((fw, ew)) = writers else {
            return Err(fail(format!(
                "{path_s}: no readable demo among {} (see the quarantined reasons)",
                src.demos.len()
            )));
        };
        let outcome = commit_tables(fw, ew, quarantined)?;
        debug_assert_eq!(outcome.rows, rows);
        Ok(outcome)
    }
}

impl Stage for Hdf5Ingest {
    type Work<'a> = &'a PathBuf;

    fn name(&self) -> &str {
        STAGE
    }

    fn scope(&self) -> String {
        self.dataset.clone()
    }

    fn units(&self) -> Result<Vec<Unit<&PathBuf>>, JobError> {
        let config = serde_json::json!({
            "ingest_output_version": INGEST_OUTPUT_VERSION,
            "schema_version": crate::schema::SCHEMA_VERSION,
            "dataset": self.dataset,
            "mapping": self.mapping,
        });
        let config_hash = hex::encode(Sha256::digest(config.to_string().as_bytes()));
        let mut units = Vec::new();
        for f in &self.files {
            let fp = fingerprint(f).map_err(|e| JobError::Plan(e.to_string()))?;
            units.push(Unit {
                work: f,
                spec: UnitSpec {
                    id: self.unit_id(f),
                    inputs: vec![fp],
                    config_hash: config_hash.clone(),
                },
            });
        }
        units.sort_by(|a, b| a.spec.id.cmp(&b.spec.id));
        Ok(units)
    }

    fn run_unit(&self, f: &&PathBuf, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        self.ingest_file(f, ctx)
    }
}
