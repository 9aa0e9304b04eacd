//! `flowret flow`: dense optical flow of every frame of one camera, from the `frames` table into
//! `flows/dataset=<name>/part-<unit>.parquet`, one job unit per frames file.
//!
//! For frame `t` of an episode of `T` frames the pair is `(t, min(t + k, T - 1))` (FlowRetrieval's
//! clipping at the episode end), both resized to the flow resolution first; the effective gap is
//! stored with the field, so the last frame's zero-gap (zero) flow is recognisable.

use std::collections::BTreeSet;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, FixedSizeListArray, Float16Array, Float32Array, StringArray, StructArray,
    UInt32Array,
};
use arrow::datatypes::{DataType, Schema, SchemaRef};
use arrow::record_batch::RecordBatch;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};
use parquet::arrow::ProjectionMask;
use rayon::prelude::*;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::flow::color::{self, ColorMode, Planes};
use crate::flow::pool::pool_fields;
use crate::flow::{FlowEstimator, FlowField};
use crate::job::{
    InputFingerprint, JobError, OnError, OutputFile, Quarantined, Stage, Unit, UnitContext,
    UnitFailure, UnitOutcome, UnitSpec,
};
use crate::schema;
use crate::store::parquet::{
    writer_properties, writer_properties_byte_stream_split, ParquetInput, TableWriter,
    ROW_GROUP_TARGET_BYTES,
};
use crate::store::{layout, Root};

/// Stage name, the ledger folder.
pub const STAGE: &str = "flow";
/// Bumped when the flow stage's output for the same input changes, so old units are redone.
pub const FLOW_OUTPUT_VERSION: u32 = 1;
/// Frame gap of FlowRetrieval's released code (`k = 8`, method.md stage 1).
pub const DEFAULT_K: usize = 8;
/// Flow resolution of FlowRetrieval (fields stored at 128x128, method.md stage 1).
pub const DEFAULT_SIZE: u32 = 128;
/// Side the field is stored at by default: the motion VAE's input side (`train-vae` pools
/// flows to 64x64 on the CPU, the JAX peer's size), which is also a multiple of the policy's
/// 32x32 flow target. Storing the 128x128 estimate at full size costs four times the bytes for
/// values no consumer reads.
pub const DEFAULT_STORED_SIDE: u32 = 64;
/// Memory the Parquet writer holds per pending f16 value (a `ByteArray` of 2 bytes with its
/// shared-buffer handle), for sizing row groups.
const F16_WRITER_BYTES_PER_VALUE: usize = 32;
/// Rows read from a frames file per batch (one batch of encoded pictures in memory at a time).
const READ_BATCH_ROWS: usize = 256;

crate::choice_enum! {
    /// Number format of the stored field.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum Precision {
        /// IEEE half precision: half the storage (steps of 1/32 px below 64 px of motion); slower
        /// to write (Parquet stores it as 2-byte fixed-length byte arrays).
        F16 = "f16",
        /// Single precision (the default): exact, fastest to write and read.
        F32 = "f32",
    }
}

/// Errors setting up a flow job.
#[derive(Debug, thiserror::Error)]
pub enum FlowStageError {
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    #[error("{root}: no frames for dataset {dataset:?} (run `flowret ingest` first); datasets with frames: {available:?}")]
    NoFrames {
        root: String,
        dataset: String,
        available: Vec<String>,
    },
    #[error("{root}: no frames table (run `flowret ingest` first)")]
    Empty { root: String },
    #[error("--k {0}: the frame gap must be at least 1")]
    Gap(usize),
    #[error("--size {0}x{1}: the flow resolution must be at least 8x8")]
    Size(u32, u32),
    #[error("--store-pool {pool}: must be at least 1 and divide both sides of the {width}x{height} flow resolution")]
    StorePool { pool: u32, width: u32, height: u32 },
}

/// What the stage is asked to do.
#[derive(Debug, Clone)]
pub struct FlowOptions {
    /// Datasets to process; empty means every dataset with frames.
    pub datasets: Vec<String>,
    /// Camera column; `None` takes each file's primary camera (its first image column).
    pub camera: Option<String>,
    /// Frame gap `k`.
    pub k: usize,
    /// Flow resolution, width x height: the frames are resized to it and the field is
    /// estimated on it.
    pub size: (u32, u32),
    /// Block-mean factor from the estimated field to the stored one: the stored grid is
    /// `size / store_pool`, its values still in pixels of `size` (1 stores the field whole).
    pub store_pool: u32,
    pub precision: Precision,
    /// What of each picture the estimator sees.
    pub color: ColorMode,
}

/// The default `store_pool` for a flow resolution: the largest factor that divides both sides
/// and keeps the longer stored side at least [`DEFAULT_STORED_SIDE`] (1 below that size).
pub fn default_store_pool(size: (u32, u32)) -> u32 {
    let most = (size.0.max(size.1) / DEFAULT_STORED_SIDE).max(1);
    (1..=most)
        .rev()
        .find(|p| size.0 % p == 0 && size.1 % p == 0)
        .unwrap_or(1)
}

/// One frames file of a dataset: a unit of the flow stage.
pub struct FramesPart {
    dataset: String,
    /// The frames unit: the file name between `part-` and `.parquet`.
    unit: String,
    info: crate::store::ObjectInfo,
}

/// A flow job over the frames of one or more datasets.
pub struct FlowStage<E: FlowEstimator> {
    root: Root,
    estimator: E,
    opts: FlowOptions,
    parts: Vec<FramesPart>,
}

impl Precision {
    /// The Arrow type of the field's values.
    pub fn data_type(self) -> DataType {
        match self {
            Precision::F16 => DataType::Float16,
            Precision::F32 => DataType::Float32,
        }
    }
}

fn dataset_of(rel: &str) -> Option<(&str, &str)> {
    layout::parse_table_part(layout::FRAMES, rel)
}

impl<E: FlowEstimator> FlowStage<E> {
    /// Lists the frames files of the chosen datasets.
    pub fn new(root: &Root, estimator: E, opts: FlowOptions) -> Result<Self, FlowStageError> {
        if opts.k == 0 {
            return Err(FlowStageError::Gap(opts.k));
        }
        if opts.size.0 < 8 || opts.size.1 < 8 {
            return Err(FlowStageError::Size(opts.size.0, opts.size.1));
        }
        let pool = opts.store_pool;
        if pool == 0 || opts.size.0 % pool != 0 || opts.size.1 % pool != 0 {
            return Err(FlowStageError::StorePool {
                pool,
                width: opts.size.0,
                height: opts.size.1,
            });
        }
        let mut parts: Vec<FramesPart> = root
            .list(layout::FRAMES)?
            .into_iter()
            .filter_map(|info| {
                let (d, u) = dataset_of(&info.rel)?;
                Some(FramesPart {
                    dataset: d.to_string(),
                    unit: u.to_string(),
                    info: info.clone(),
                })
            })
            .collect();
        let available: BTreeSet<String> = parts.iter().map(|p| p.dataset.clone()).collect();
        if available.is_empty() {
            return Err(FlowStageError::Empty {
                root: root.display().to_string(),
            });
        }
        for d in &opts.datasets {
            if !available.contains(d) {
                return Err(FlowStageError::NoFrames {
                    root: root.display().to_string(),
                    dataset: d.clone(),
                    available: available.iter().cloned().collect(),
                });
            }
        }
        if !opts.datasets.is_empty() {
            parts.retain(|p| opts.datasets.contains(&p.dataset));
        }
        parts.sort_by(|a, b| (&a.dataset, &a.unit).cmp(&(&b.dataset, &b.unit)));
        Ok(FlowStage {
            root: root.clone(),
            estimator,
            opts,
            parts,
        })
    }

    fn unit_id(p: &FramesPart) -> String {
        format!("{}/{}", p.dataset, p.unit)
    }

    fn config(&self) -> serde_json::Value {
        let mut config = serde_json::json!({
            "flow_output_version": FLOW_OUTPUT_VERSION,
            "schema_version": schema::table_version(layout::FLOWS),
            "estimator": self.estimator.name(),
            "estimator_config": self.estimator.config(),
            "camera": self.opts.camera,
            "k": self.opts.k,
            "width": self.opts.size.0,
            "height": self.opts.size.1,
            "store_pool": self.opts.store_pool,
            "stored_width": self.stored().0,
            "stored_height": self.stored().1,
            "precision": self.opts.precision,
        });
        // Luma, the first mode, adds no key: its flows' configuration (and so their bytes and
        // their up-to-date check) stays what it was before the colour modes.
        if self.opts.color != ColorMode::Luma {
            config["color"] = serde_json::json!(self.opts.color);
        }
        config
    }

    /// The stored grid, width x height.
    fn stored(&self) -> (u32, u32) {
        let (w, h) = self.opts.size;
        (w / self.opts.store_pool, h / self.opts.store_pool)
    }

    /// The frames file as the user sees it, for messages.
    fn display(&self, p: &FramesPart) -> String {
        format!(
            "{}/{}",
            self.root.display().trim_end_matches('/'),
            p.info.rel
        )
    }

    fn open_frames(
        &self,
        p: &FramesPart,
        display: &str,
    ) -> Result<ParquetRecordBatchReaderBuilder<ParquetInput>, String> {
        ParquetInput::reader(&self.root, &p.info.rel, display)
    }

    fn run_part(&self, p: &FramesPart, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        let fail = |e: String| UnitFailure::failed(e);
        let display = self.display(p);
        let builder = self.open_frames(p, &display).map_err(fail)?;
        let arrow_schema = builder.schema().clone();
        schema::check_version(&display, arrow_schema.metadata())
            .map_err(|e| fail(e.to_string()))?;
        let camera = schema::pick_camera(&arrow_schema, self.opts.camera.as_deref())
            .map_err(|e| fail(format!("{display}: {e}")))?;
        let wanted = ["split", "episode_id", "step", camera.as_str()];
        let mut roots = Vec::new();
        for name in wanted {
            let i = arrow_schema
                .index_of(name)
                .map_err(|_| fail(format!("{display}: no column {name:?}")))?;
            roots.push(i);
        }
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        let reader = builder
            .with_projection(mask)
            .with_batch_size(READ_BATCH_ROWS)
            .build()
            .map_err(|e| fail(format!("{display}: {e}")))?;

        let out_schema = self.out_schema(&camera);
        let rel = layout::table_part(layout::FLOWS, &p.dataset, &p.unit);
        // f32 values are byte-split (a fifth smaller on both the Bridge fixture and peg
        // world); f16 is stored plain, since DuckDB reads byte-split only for 4- and 8-byte
        // types and every flows file must stay readable by it.
        let props = match self.opts.precision {
            Precision::F32 => writer_properties_byte_stream_split(&out_schema, &["flow"]),
            Precision::F16 => writer_properties(&out_schema),
        };
        let mut writer = TableWriter::create_with(&self.root, &rel, &out_schema, props)
            .map_err(|e| fail(e.to_string()))?;
        let mut rows = RowsBuilder::new(
            out_schema,
            self.opts.precision,
            &camera,
            self.opts.size,
            self.opts.store_pool,
        );
        let mut quarantined = Vec::new();
        let mut episodes = EpisodeReader::new(reader, &display, &camera);
        while let Some(ep) = episodes.next_episode().map_err(fail)? {
            if ctx.aborted() {
                return Err(UnitFailure::Aborted);
            }
            match self.episode_flows(&ep, &display, &camera) {
                Ok(flows) => {
                    ctx.add_rows(flows.len() as u64);
                    rows.push(&ep, flows);
                }
                Err(q) => match ctx.on_error {
                    OnError::Fail => return Err(fail(q.to_string())),
                    OnError::Skip => quarantined.push(q),
                },
            }
            if rows.approx_bytes() >= ROW_GROUP_TARGET_BYTES {
                writer
                    .write_row_group(&rows.take().map_err(fail)?)
                    .map_err(|e| fail(e.to_string()))?;
            }
        }
        if rows.len() > 0 {
            writer
                .write_row_group(&rows.take().map_err(fail)?)
                .map_err(|e| fail(e.to_string()))?;
        }
        if ctx.aborted() {
            return Err(UnitFailure::Aborted);
        }
        let path = writer.rel().to_string();
        let (rows, bytes) = writer.commit().map_err(|e| fail(e.to_string()))?;
        Ok(UnitOutcome {
            outputs: vec![OutputFile { path, rows, bytes }],
            rows,
            quarantined,
        })
    }

    fn out_schema(&self, camera: &str) -> SchemaRef {
        let mut meta = schema::table_metadata(layout::FLOWS);
        let mut config = self.config();
        config["camera"] = serde_json::Value::String(camera.to_string());
        config["layout"] = "row-major (y, x) over the stored grid, interleaved (u, v), each value the mean of a store_pool x store_pool block of the field estimated at width x height, in pixels of width x height".into();
        meta.insert(META_FLOW.to_string(), config.to_string());
        let (w, h) = self.stored();
        Arc::new(Schema::new_with_metadata(
            schema::flow_fields(self.opts.precision.data_type(), w, h),
            meta,
        ))
    }

    /// Decodes and resizes every frame of the episode, then computes each frame's flow; both in
    /// parallel. A picture that does not decode quarantines the episode.
    fn episode_flows(
        &self,
        ep: &Episode,
        display: &str,
        camera: &str,
    ) -> Result<Vec<(u32, FlowField)>, Quarantined> {
        let (w, h) = (self.opts.size.0 as usize, self.opts.size.1 as usize);
        let frames: Vec<Planes> = ep
            .images
            .par_iter()
            .enumerate()
            .map(|(t, bytes)| {
                decode_planes(bytes, w, h, self.opts.color).map_err(|e| Quarantined {
                    file: display.to_string(),
                    offset: None,
                    record: None,
                    key: Some(camera.to_string()),
                    reason: format!(
                        "episode {} step {}: cannot decode the {camera} picture: {e}",
                        ep.episode_id, ep.steps[t]
                    ),
                })
            })
            .collect::<Result<_, _>>()?;
        let last = frames.len() - 1;
        Ok((0..frames.len())
            .into_par_iter()
            .map(|t| {
                let next = (t + self.opts.k).min(last);
                let field = if next == t {
                    FlowField::zeros(w, h)
                } else {
                    color::estimate(&self.estimator, &frames[t], &frames[next])
                };
                ((next - t) as u32, field)
            })
            .collect())
    }
}

pub use crate::schema::META_FLOW;

fn decode_planes(bytes: &[u8], w: usize, h: usize, mode: ColorMode) -> Result<Planes, String> {
    let img = image::load_from_memory(bytes).map_err(|e| e.to_string())?;
    Ok(Planes::from_image(&img, Some((w, h)), mode))
}

/// One episode's rows of a frames file: key columns and the camera's encoded pictures.
struct Episode {
    split: String,
    episode_id: String,
    steps: Vec<u32>,
    images: Vec<Vec<u8>>,
}

/// Groups a frames file's rows (episodes are contiguous, steps in order) into episodes.
struct EpisodeReader<'a> {
    reader: ParquetRecordBatchReader,
    display: &'a str,
    camera: &'a str,
    pending: Option<Episode>,
    done: bool,
    ready: std::collections::VecDeque<Episode>,
    row: u64,
}

impl<'a> EpisodeReader<'a> {
    fn new(reader: ParquetRecordBatchReader, display: &'a str, camera: &'a str) -> Self {
        EpisodeReader {
            reader,
            display,
            camera,
            pending: None,
            done: false,
            ready: Default::default(),
            row: 0,
        }
    }

    fn next_episode(&mut self) -> Result<Option<Episode>, String> {
        while self.ready.is_empty() && !self.done {
            match self.reader.next() {
                None => {
                    self.done = true;
                    self.ready.extend(self.pending.take());
                }
                Some(batch) => {
                    let batch = batch.map_err(|e| format!("{}: {e}", self.display))?;
                    self.absorb(&batch)?;
                }
            }
        }
        Ok(self.ready.pop_front())
    }

    fn absorb(&mut self, batch: &RecordBatch) -> Result<(), String> {
        let col = |name: &str| {
            batch
                .column_by_name(name)
                .ok_or_else(|| format!("{}: no column {name:?}", self.display))
        };
        let bad = |name: &str| format!("{}: column {name:?} has an unexpected type", self.display);
        let split = col("split")?
            .as_any()
            .downcast_ref::<StringArray>()
            .ok_or_else(|| bad("split"))?;
        let ids = col("episode_id")?
            .as_any()
            .downcast_ref::<StringArray>()
            .ok_or_else(|| bad("episode_id"))?;
        let steps = col("step")?
            .as_any()
            .downcast_ref::<UInt32Array>()
            .ok_or_else(|| bad("step"))?;
        let images = col(self.camera)?
            .as_any()
            .downcast_ref::<StructArray>()
            .ok_or_else(|| bad(self.camera))?;
        let bytes = images
            .column_by_name("bytes")
            .and_then(|c| c.as_any().downcast_ref::<arrow::array::BinaryArray>())
            .ok_or_else(|| bad(self.camera))?;
        for i in 0..batch.num_rows() {
            let row = self.row + i as u64;
            if ids.is_null(i) || steps.is_null(i) || bytes.is_null(i) || split.is_null(i) {
                return Err(format!(
                    "{}: row {row}: a key or picture is NULL",
                    self.display
                ));
            }
            let id = ids.value(i);
            let step = steps.value(i);
            let same = self.pending.as_ref().is_some_and(|e| e.episode_id == id);
            if same {
                let ep = self.pending.as_mut().expect("pending episode");
                let expected = ep.steps.len() as u32;
                if step != expected {
                    return Err(format!(
                        "{}: row {row}: episode {id} has step {step} where step {expected} was expected (frames out of order)",
                        self.display
                    ));
                }
            } else {
                if step != 0 {
                    return Err(format!(
                        "{}: row {row}: episode {id} starts at step {step}, not 0",
                        self.display
                    ));
                }
                self.ready.extend(self.pending.take());
                self.pending = Some(Episode {
                    split: split.value(i).to_string(),
                    episode_id: id.to_string(),
                    steps: Vec::new(),
                    images: Vec::new(),
                });
            }
            let ep = self.pending.as_mut().expect("pending episode");
            ep.steps.push(step);
            ep.images.push(bytes.value(i).to_vec());
        }
        self.row += batch.num_rows() as u64;
        Ok(())
    }
}

/// Accumulates output rows until a row group is full.
struct RowsBuilder {
    schema: SchemaRef,
    precision: Precision,
    camera: String,
    /// The estimated field's size, width x height.
    size: (u32, u32),
    store_pool: u32,
    split: Vec<String>,
    episode_id: Vec<String>,
    step: Vec<u32>,
    k_effective: Vec<u32>,
    values: Vec<f32>,
    max_mag: Vec<f32>,
    mean_mag: Vec<f32>,
}

impl RowsBuilder {
    fn new(
        schema: SchemaRef,
        precision: Precision,
        camera: &str,
        size: (u32, u32),
        store_pool: u32,
    ) -> Self {
        RowsBuilder {
            schema,
            precision,
            camera: camera.to_string(),
            size,
            store_pool,
            split: vec![],
            episode_id: vec![],
            step: vec![],
            k_effective: vec![],
            values: vec![],
            max_mag: vec![],
            mean_mag: vec![],
        }
    }

    fn len(&self) -> usize {
        self.step.len()
    }

    /// What the pending rows cost the Parquet writer: f16 values go through its
    /// fixed-length-byte-array path, one small buffer per value, so they count far more than
    /// their two bytes (measured: peak memory 416 MB for f16 against 175 MB for f32 on the
    /// Bridge fixture with 64 MiB row groups).
    fn approx_bytes(&self) -> usize {
        let per_value = match self.precision {
            Precision::F16 => F16_WRITER_BYTES_PER_VALUE,
            Precision::F32 => 4,
        };
        self.values.len() * per_value
    }

    fn push(&mut self, ep: &Episode, flows: Vec<(u32, FlowField)>) {
        for (t, (gap, f)) in flows.into_iter().enumerate() {
            self.split.push(ep.split.clone());
            self.episode_id.push(ep.episode_id.clone());
            self.step.push(ep.steps[t]);
            self.k_effective.push(gap);
            let (mut max, mut sum) = (0.0f32, 0.0f64);
            for uv in f.uv.chunks_exact(2) {
                let m = (uv[0] * uv[0] + uv[1] * uv[1]).sqrt();
                max = max.max(m);
                sum += m as f64;
            }
            // The magnitudes are of the estimated field, before pooling, so the small-motion
            // filter means the same whatever grid the field is stored at.
            self.max_mag.push(max);
            self.mean_mag
                .push((sum / (f.uv.len() / 2).max(1) as f64) as f32);
            let pool = self.store_pool as usize;
            if pool == 1 {
                self.values.extend_from_slice(&f.uv);
            } else {
                self.values
                    .extend(pool_fields(&f.uv, 1, f.height, f.width, pool));
            }
        }
    }

    fn take(&mut self) -> Result<RecordBatch, String> {
        let n = self.len();
        let item_field = match self
            .schema
            .field_with_name("flow")
            .map(|f| f.data_type().clone())
        {
            Ok(DataType::FixedSizeList(f, _)) => f,
            _ => return Err("internal: flows schema has no fixed-size flow column".into()),
        };
        let (width, height) = (self.size.0 / self.store_pool, self.size.1 / self.store_pool);
        let len = 2 * width as i32 * height as i32;
        let values: ArrayRef = match self.precision {
            Precision::F32 => Arc::new(Float32Array::from(std::mem::take(&mut self.values))),
            Precision::F16 => Arc::new(Float16Array::from(
                std::mem::take(&mut self.values)
                    .into_iter()
                    .map(half::f16::from_f32)
                    .collect::<Vec<_>>(),
            )),
        };
        let flow = FixedSizeListArray::try_new(item_field, len, values, None)
            .map_err(|e| format!("internal: flow column: {e}"))?;
        let columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(std::mem::take(&mut self.split))),
            Arc::new(StringArray::from(std::mem::take(&mut self.episode_id))),
            Arc::new(UInt32Array::from(std::mem::take(&mut self.step))),
            Arc::new(StringArray::from(vec![self.camera.as_str(); n])),
            Arc::new(UInt32Array::from(std::mem::take(&mut self.k_effective))),
            Arc::new(UInt32Array::from(vec![height; n])),
            Arc::new(UInt32Array::from(vec![width; n])),
            Arc::new(flow),
            Arc::new(Float32Array::from(std::mem::take(&mut self.max_mag))),
            Arc::new(Float32Array::from(std::mem::take(&mut self.mean_mag))),
        ];
        RecordBatch::try_new(self.schema.clone(), columns)
            .map_err(|e| format!("internal: flows batch: {e}"))
    }
}

impl<E: FlowEstimator> Stage for FlowStage<E> {
    type Work<'a>
        = &'a FramesPart
    where
        E: 'a;

    fn name(&self) -> &str {
        STAGE
    }

    fn scope(&self) -> String {
        let mut d: Vec<&str> = self.parts.iter().map(|p| p.dataset.as_str()).collect();
        d.dedup();
        d.join(",")
    }

    fn units(&self) -> Result<Vec<Unit<&FramesPart>>, JobError> {
        let config_hash = hex::encode(Sha256::digest(self.config().to_string().as_bytes()));
        Ok(self
            .parts
            .iter()
            .map(|p| Unit {
                work: p,
                spec: UnitSpec {
                    id: Self::unit_id(p),
                    inputs: vec![InputFingerprint {
                        path: p.info.rel.clone(),
                        size: p.info.size,
                        version: p.info.version.clone(),
                    }],
                    config_hash: config_hash.clone(),
                },
            })
            .collect())
    }

    fn run_unit(&self, p: &&FramesPart, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        self.run_part(p, ctx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_paths_parse_into_dataset_and_unit() {
        assert_eq!(
            dataset_of("frames/dataset=bridge/part-bridge.tfrecord-00000-of-00001.parquet"),
            Some(("bridge", "bridge.tfrecord-00000-of-00001"))
        );
        assert_eq!(
            dataset_of("frames/dataset=bridge/.part-x.parquet.staging-1-2"),
            None
        );
        assert_eq!(dataset_of("episodes/dataset=bridge/part-x.parquet"), None);
    }

    #[test]
    fn the_default_store_pool_keeps_the_stored_grid_at_the_vae_side() {
        assert_eq!(default_store_pool((128, 128)), 2);
        assert_eq!(default_store_pool((256, 256)), 4);
        assert_eq!(default_store_pool((128, 96)), 2);
        assert_eq!(default_store_pool((64, 64)), 1);
        assert_eq!(default_store_pool((32, 32)), 1);
        // 200 / 64 = 3 does not divide 200: the next smaller factor that does.
        assert_eq!(default_store_pool((200, 200)), 2);
        assert_eq!(default_store_pool((210, 210)), 3);
    }
}
