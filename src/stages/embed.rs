//! `flowret embed`: the VAE's posterior mean `mu` of every flows row (of every frames row, for
//! image-action models), into `embeddings/model=<id>/dataset=<name>/part-<unit>.parquet`.
//!
//! One job unit per (input file, model id): a new flows file is embedded alone, a new model
//! embeds everything for itself, and embeddings of other models stay until `flowret gc`.

use std::sync::Arc;

use arrow::array::{new_null_array, ArrayRef, FixedSizeListArray, Float32Array, StringArray};
use arrow::datatypes::{Field, Schema, SchemaRef};
use arrow::record_batch::RecordBatch;
use sha2::{Digest, Sha256};

use crate::input::{flow_files, frame_files, InputFile, InputSource, VaeDataError};
use crate::job::{
    InputFingerprint, JobError, OutputFile, Stage, Unit, UnitContext, UnitFailure, UnitOutcome,
    UnitSpec,
};
use crate::model::store::{self as models, ModelStoreError};
use crate::model::vae::{InputKind, Vae, VaeInput};
use crate::schema;
use crate::store::parquet::TableWriter;
use crate::store::{layout, ObjectInfo, Root};

/// Stage name, the ledger folder.
pub const STAGE: &str = "embed";
/// Bumped when the embeddings of the same flows and model change.
pub const EMBED_OUTPUT_VERSION: u32 = 1;
/// Flows rows encoded per forward pass (and per row group written).
const EMBED_BATCH: usize = 256;
/// The embeddings columns before `model_id` and `z`, as the flows table names them.
const EMBEDDING_KEYS: [&str; 7] = [
    "split",
    "episode_id",
    "step",
    "camera",
    "k_effective",
    "max_magnitude",
    "mean_magnitude",
];
/// Key of the embeddings files' metadata naming the model.
pub const META_EMBED: &str = "flowret.embed";

/// Errors setting up an embedding job.
#[derive(Debug, thiserror::Error)]
pub enum EmbedError {
    #[error(transparent)]
    Data(#[from] VaeDataError),
    #[error(transparent)]
    Model(#[from] ModelStoreError),
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
}

/// An embedding job: one model over the flows (or frames) of some datasets.
pub struct EmbedStage {
    root: Root,
    model_id: String,
    vae: Vae,
    weights: ObjectInfo,
    files: Vec<InputFile>,
}

impl EmbedStage {
    /// Loads the model (`None`: the latest trained of `kind`, flow by default) and lists the
    /// files it reads: flows, or frames for image-action models.
    pub fn new(
        root: &Root,
        model: Option<&str>,
        kind: Option<InputKind>,
        datasets: &[String],
    ) -> Result<Self, EmbedError> {
        let model_id = models::resolve(root, model, kind)?;
        let vae = models::load(root, &model_id)?;
        let rel = models::weights_path(&model_id);
        let weights = root
            .list(&format!("{}/{model_id}", models::MODELS))?
            .into_iter()
            .find(|o| o.rel == rel)
            .ok_or_else(|| ModelStoreError::NoModel {
                root: root.display().to_string(),
            })?;
        let files = match &vae.config.input {
            VaeInput::Flow => flow_files(root, datasets)?,
            VaeInput::ImageAction { camera, .. } => {
                frame_files(root, datasets, camera.as_deref())?.files
            }
        };
        Ok(EmbedStage {
            root: root.clone(),
            model_id,
            vae,
            weights,
            files,
        })
    }

    /// The model embedded with.
    pub fn model_id(&self) -> &str {
        &self.model_id
    }

    fn unit_id(&self, f: &InputFile) -> String {
        format!("{}/{}/{}", self.model_id, f.dataset, f.unit)
    }

    fn schema(&self) -> SchemaRef {
        let mut meta = schema::table_metadata(layout::EMBEDDINGS);
        meta.insert(
            META_EMBED.to_string(),
            serde_json::json!({
                "model_id": self.model_id,
                "embedding": "posterior mean mu",
                "vae_config": self.vae.config,
            })
            .to_string(),
        );
        Arc::new(Schema::new_with_metadata(
            schema::embedding_fields(self.vae.config.latent),
            meta,
        ))
    }

    fn embed_file(&self, f: &InputFile, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        let cfg = &self.vae.config;
        if cfg.input.is_flow() && (f.height, f.width) != (cfg.flow_height, cfg.flow_width) {
            return Err(UnitFailure::failed(format!(
                "{}: flows are {}x{}, model {} reads {}x{} fields",
                f.display, f.width, f.height, self.model_id, cfg.flow_width, cfg.flow_height
            )));
        }
        let out_schema = self.schema();
        let rel = layout::embedding_part(&self.model_id, &f.dataset, &f.unit);
        let mut writer =
            TableWriter::create(&self.root, &rel, &out_schema).map_err(UnitFailure::failed)?;
        let source = InputSource::of(cfg);
        // Columns copied from the input: all of them for flows; frames have no flow, so a
        // frames row's camera is the one the model read there and its flow columns are NULL.
        let copied: &[&str] = match &cfg.input {
            VaeInput::Flow => &EMBEDDING_KEYS,
            VaeInput::ImageAction { .. } => &EMBEDDING_KEYS[..3],
        };
        let mut read: Vec<&str> = copied.to_vec();
        for c in source.columns(f) {
            if !read.contains(&c) {
                read.push(c);
            }
        }
        let d = cfg.latent;
        let item = Arc::new(Field::new_list_field(
            arrow::datatypes::DataType::Float32,
            true,
        ));
        let mut reader = f
            .read(&self.root, None, &read)
            .map_err(UnitFailure::failed)?;
        // Batches of the reader are READ_BATCH_ROWS long; encode them as they come.
        for batch in &mut reader {
            if ctx.aborted() {
                return Err(UnitFailure::Aborted);
            }
            let batch = batch.map_err(UnitFailure::failed)?;
            let n = batch.num_rows();
            for start in (0..n).step_by(EMBED_BATCH) {
                let part = batch.slice(start, EMBED_BATCH.min(n - start));
                let m = part.num_rows();
                let x = source.inputs(&part, f).map_err(UnitFailure::failed)?;
                let xt = cfg.input_tensor(x).map_err(UnitFailure::failed)?;
                let (mu, _) = self.vae.encode(&xt).map_err(UnitFailure::failed)?;
                let z: Vec<f32> = mu
                    .flatten_all()
                    .and_then(|t| t.to_vec1::<f32>())
                    .map_err(UnitFailure::failed)?;
                let z = FixedSizeListArray::try_new(
                    item.clone(),
                    d as i32,
                    Arc::new(Float32Array::from(z)),
                    None,
                )
                .map_err(|e| format!("internal: z column: {e}"))?;
                let mut cols: Vec<ArrayRef> = Vec::with_capacity(out_schema.fields().len());
                for field in &out_schema.fields()[..EMBEDDING_KEYS.len()] {
                    let name = field.name().as_str();
                    let col: ArrayRef = if copied.contains(&name) {
                        part.column_by_name(name)
                            .cloned()
                            .ok_or_else(|| format!("{}: no column {name:?}", f.display))?
                    } else if name == "camera" {
                        Arc::new(StringArray::from(vec![f.camera.as_str(); m]))
                    } else {
                        new_null_array(field.data_type(), m)
                    };
                    cols.push(col);
                }
                cols.push(Arc::new(StringArray::from(vec![self.model_id.as_str(); m])));
                cols.push(Arc::new(z));
                let out = RecordBatch::try_new(out_schema.clone(), cols)
                    .map_err(|e| format!("{}: {e}", f.display))?;
                writer.write_row_group(&out).map_err(UnitFailure::failed)?;
                ctx.add_rows(m as u64);
            }
        }
        let path = writer.rel().to_string();
        let (rows, bytes) = writer.commit().map_err(UnitFailure::failed)?;
        Ok(UnitOutcome {
            outputs: vec![OutputFile { path, rows, bytes }],
            rows,
            quarantined: vec![],
        })
    }
}

impl Stage for EmbedStage {
    type Work<'a> = &'a InputFile;

    fn name(&self) -> &str {
        STAGE
    }

    fn scope(&self) -> String {
        let mut d: Vec<&str> = self.files.iter().map(|f| f.dataset.as_str()).collect();
        d.dedup();
        format!("{}/{}", self.model_id, d.join(","))
    }

    fn units(&self) -> Result<Vec<Unit<&InputFile>>, JobError> {
        let config_hash = hex::encode(Sha256::digest(
            format!("{EMBED_OUTPUT_VERSION}\u{1f}{}", self.model_id).as_bytes(),
        ));
        Ok(self
            .files
            .iter()
            .map(|f| Unit {
                work: f,
                spec: UnitSpec {
                    id: self.unit_id(f),
                    inputs: vec![
                        InputFingerprint {
                            path: f.info.rel.clone(),
                            size: f.info.size,
                            version: f.info.version.clone(),
                        },
                        InputFingerprint {
                            path: self.weights.rel.clone(),
                            size: self.weights.size,
                            version: self.weights.version.clone(),
                        },
                    ],
                    config_hash: config_hash.clone(),
                },
            })
            .collect())
    }

    fn run_unit(&self, f: &&InputFile, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        self.embed_file(f, ctx)
    }
}

/// What `flowret gc` removed (or would remove).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct GcSummary {
    pub kept_models: Vec<String>,
    pub removed_files: Vec<String>,
    pub removed_records: usize,
    pub bytes: u64,
}

/// Removes the embeddings (files and ledger records) of every model not in `keep`
/// (default: the latest trained model of each input kind). With `dry_run`, only reports.
pub fn gc(root: &Root, keep: &[String], dry_run: bool) -> Result<GcSummary, EmbedError> {
    let kept = if keep.is_empty() {
        // The latest model of each input kind that has one.
        let mut kept = vec![models::resolve(root, None, Some(InputKind::Flow))?];
        if let Ok(m) = models::resolve(root, None, Some(InputKind::ImageAction)) {
            kept.push(m);
        }
        kept
    } else {
        keep.to_vec()
    };
    let mut s = GcSummary {
        kept_models: kept.clone(),
        ..Default::default()
    };
    for o in root.list(layout::EMBEDDINGS)? {
        let model = o
            .rel
            .strip_prefix(layout::EMBEDDINGS)
            .and_then(|r| r.strip_prefix("/model="))
            .and_then(|r| r.split_once('/'))
            .map(|(m, _)| m.to_string());
        if let Some(m) = model {
            if !kept.contains(&m) {
                s.bytes += o.size;
                if !dry_run {
                    root.delete(&o.rel)?;
                }
                s.removed_files.push(o.rel);
            }
        }
    }
    let prefix = format!("{}/{STAGE}", layout::JOBS);
    for o in root.list(&prefix)? {
        let unit_model = o
            .rel
            .strip_prefix(&prefix)
            .and_then(|r| r.strip_prefix('/'))
            .filter(|r| !r.starts_with('_') && r.ends_with(".json"))
            .and_then(|r| r.split_once('/'))
            .map(|(m, _)| m.to_string());
        if let Some(m) = unit_model {
            if !kept.contains(&m) {
                s.removed_records += 1;
                if !dry_run {
                    root.delete(&o.rel)?;
                }
            }
        }
    }
    Ok(s)
}
