//! The training input layer, below the stages that train and embed: the `flows` table for the
//! motion VAE, the `frames` table's (picture, action) pairs for Behavior Retrieval's
//! state-action VAE, or a policy's prepared samples; the rows of a row group as model inputs, the train/validation split by episode, and a bounded,
//! seed-deterministic training stream.
//!
//! The stream never holds the dataset in memory. Row groups are visited in a seeded random
//! order per epoch; consecutive row groups are loaded into a buffer of at most
//! `buffer_rows` training rows (a *chunk*), and the chunk's rows are drawn in a seeded random
//! order, one batch per step. Which chunk and which rows a step uses is computed from the
//! footers alone, so a resumed run loads exactly the chunk an uninterrupted run would have.

use arrow::array::{
    Array, BinaryArray, FixedSizeListArray, Float16Array, Float32Array, StringArray, StructArray,
    UInt32Array,
};
use arrow::datatypes::DataType;
use arrow::record_batch::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;
use sha2::{Digest, Sha256};

use rayon::prelude::*;

use crate::model::rng;
use crate::model::vae::{VaeConfig, VaeInput};
use crate::store::parquet::ParquetInput;
use crate::store::{layout, ObjectInfo, Root};

/// Rows decoded per Arrow batch while reading a row group.
const READ_BATCH_ROWS: usize = 256;
/// Random stream of the per-epoch row-group order.
const STREAM_EPOCH: u64 = 1 << 32;
/// Random stream of the row order inside a chunk.
const STREAM_CHUNK: u64 = 2 << 32;
/// Fixed seed of the validation row groups' order: the validation set does not move with the
/// training seed, so runs with different seeds are compared on the same rows.
const VALIDATION_ORDER_SEED: u64 = 0x7661_6c69_6461_7465;

/// Errors reading a model's training data (flows, or frames for image-action models).
#[derive(Debug, thiserror::Error)]
pub enum VaeDataError {
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    /// A file that is not what its table promises; the message names it.
    #[error("{0}")]
    Bad(String),
    #[error("{root}: no {table} for dataset {dataset:?} (run `flowret {stage}` first); datasets with {table}: {available:?}")]
    NoDataset {
        root: String,
        table: &'static str,
        stage: &'static str,
        dataset: String,
        available: Vec<String>,
    },
    #[error("{root}: no {table} table (run `flowret {stage}` first)")]
    Empty {
        root: String,
        table: &'static str,
        stage: &'static str,
    },
}

/// Where a model's inputs come from, and how a row becomes one.
#[derive(Debug, Clone, PartialEq)]
pub enum InputSource {
    /// The `flow` column of the flows table, average-pooled by `pool`.
    Flow { pool: usize },
    /// The picture of each file's camera ([`InputFile::camera`]) resized to `side x side` RGB
    /// in `[0, 1]`, with the `action` broadcast to `action_dim` further planes (raw values).
    ImageAction { side: usize, action_dim: usize },
    /// A policy's prepared samples (the `policy-samples` stage's files): each row as the
    /// picture's values in `[0, 1]`, then the flow field, the action chunk and the state.
    PolicySample(SampleLayout),
}

impl InputSource {
    /// How the model of `cfg` reads its rows.
    pub fn of(cfg: &VaeConfig) -> Self {
        match &cfg.input {
            VaeInput::Flow => InputSource::Flow { pool: cfg.pool },
            VaeInput::ImageAction { action_dim, .. } => InputSource::ImageAction {
                side: cfg.flow_height,
                action_dim: *action_dim,
            },
        }
    }

    /// Values of one input built from `file`'s rows.
    fn input_len(&self, file: &InputFile) -> usize {
        match self {
            InputSource::Flow { pool } => 2 * (file.height / pool) * (file.width / pool),
            InputSource::ImageAction {
                side, action_dim, ..
            } => side * side * (crate::model::vae::COLOUR_PLANES + action_dim),
            InputSource::PolicySample(layout) => layout.row_len(),
        }
    }

    /// Every row of `batch` (read from `file` with [`InputSource::columns`]) as inputs.
    pub fn inputs(&self, batch: &RecordBatch, file: &InputFile) -> Result<Vec<f32>, VaeDataError> {
        match self {
            InputSource::Flow { pool } => {
                field_inputs(batch, &file.display, file.height, file.width, *pool)
            }
            InputSource::ImageAction { side, action_dim } => {
                image_action_inputs(batch, &file.display, &file.camera, *side, *action_dim)
            }
            InputSource::PolicySample(layout) => layout.rows(batch, &file.display),
        }
    }

    /// The columns [`InputSource::inputs`] reads from `file`.
    pub fn columns<'a>(&self, file: &'a InputFile) -> Vec<&'a str> {
        match self {
            InputSource::Flow { .. } => vec!["flow"],
            InputSource::ImageAction { .. } => {
                vec!["episode_id", "step", file.camera.as_str(), "action"]
            }
            InputSource::PolicySample(layout) => layout.columns(),
        }
    }
}

/// One file of the flows table (or of the frames table, for image-action models), with what
/// its footer says.
#[derive(Debug, Clone)]
pub struct InputFile {
    pub dataset: String,
    /// The unit: the name between `part-` and `.parquet`.
    pub unit: String,
    pub info: ObjectInfo,
    /// The path as the user sees it, for messages.
    pub display: String,
    /// The camera an image-action model reads from this frames file (empty for flows files).
    pub camera: String,
    /// The stored flow fields' size (0 for frames files).
    pub height: usize,
    pub width: usize,
    /// Rows of each row group.
    pub row_groups: Vec<usize>,
}

/// What the frames files of an image-action model hold: the files (each with its camera) and
/// the action width.
#[derive(Debug, Clone)]
pub struct FramesInputs {
    pub files: Vec<InputFile>,
    pub action_dim: usize,
}

/// Every frames file of the chosen datasets (all when empty), sorted, with their footers read
/// and checked to hold `camera` (`None`: each file's primary, first image, camera) and a
/// float `action` vector of one width.
pub fn frame_files(
    root: &Root,
    datasets: &[String],
    camera: Option<&str>,
) -> Result<FramesInputs, VaeDataError> {
    let mut files = list_parts(root, layout::FRAMES, "ingest", datasets)?;
    let mut action_dim: Option<(usize, String)> = None;
    for f in &mut files {
        let builder = f.read_footer(root)?;
        let schema = builder.schema();
        f.camera = crate::schema::pick_camera(schema, camera)
            .map_err(|e| VaeDataError::Bad(format!("{}: {e}", f.display)))?;
        let width = match schema.field_with_name("action").map(|x| x.data_type()) {
            Ok(DataType::FixedSizeList(item, n)) if item.data_type() == &DataType::Float32 => {
                *n as usize
            }
            Ok(other) => {
                return Err(VaeDataError::Bad(format!(
                    "{}: column \"action\" is {other}, not a fixed-size list of f32",
                    f.display
                )))
            }
            Err(_) => {
                return Err(VaeDataError::Bad(format!(
                    "{}: no \"action\" column (the dataset's mapping gives it no action)",
                    f.display
                )))
            }
        };
        match &action_dim {
            Some((n, first)) if *n != width => {
                return Err(VaeDataError::Bad(format!(
                    "{}: actions have {width} dimensions, but {first} has {n}; train on datasets of one action width (--dataset)",
                    f.display
                )))
            }
            Some(_) => {}
            None => action_dim = Some((width, f.display.clone())),
        }
    }
    Ok(FramesInputs {
        files,
        action_dim: action_dim.map_or(0, |(n, _)| n),
    })
}

/// Width of the frames files' `state` vector: 0 when the files have none, or not all of them one
/// of one width (a policy's state input and an export's state feature need one width).
pub fn state_width(root: &Root, files: &[InputFile]) -> Result<usize, VaeDataError> {
    let mut width = None;
    for f in files {
        let b = f.reader(root)?;
        let w = match b.schema().field_with_name("state").map(|x| x.data_type()) {
            Ok(DataType::FixedSizeList(item, n)) if item.data_type() == &DataType::Float32 => {
                *n as usize
            }
            _ => 0,
        };
        match width {
            Some(x) if x != w => return Ok(0),
            _ => width = Some(w),
        }
    }
    Ok(width.unwrap_or(0))
}

/// The `camera` pictures and `action` vectors of a frames batch as image-action inputs: per
/// pixel of the `side x side` RGB picture (bilinear resize, values in `[0, 1]`), the three
/// colours then the `action_dim` action values. Pictures decode in parallel.
pub fn image_action_inputs(
    batch: &RecordBatch,
    display: &str,
    camera: &str,
    side: usize,
    action_dim: usize,
) -> Result<Vec<f32>, VaeDataError> {
    let bad = |m: String| VaeDataError::Bad(format!("{display}: {m}"));
    let col = |name: &str| {
        batch
            .column_by_name(name)
            .ok_or_else(|| bad(format!("no column {name:?}")))
    };
    let ids = col("episode_id")?
        .as_any()
        .downcast_ref::<StringArray>()
        .ok_or_else(|| bad("column \"episode_id\" is not a string".into()))?;
    let steps = col("step")?
        .as_any()
        .downcast_ref::<UInt32Array>()
        .ok_or_else(|| bad("column \"step\" is not u32".into()))?;
    let bytes = col(camera)?
        .as_any()
        .downcast_ref::<StructArray>()
        .and_then(|s| s.column_by_name("bytes"))
        .and_then(|c| c.as_any().downcast_ref::<BinaryArray>())
        .ok_or_else(|| bad(format!("column {camera:?} is not an image column")))?;
    let actions = col("action")?
        .as_any()
        .downcast_ref::<FixedSizeListArray>()
        .filter(|a| a.value_length() as usize == action_dim)
        .ok_or_else(|| {
            bad(format!(
                "column \"action\" is not a list of {action_dim} floats"
            ))
        })?;
    let values = actions
        .values()
        .as_any()
        .downcast_ref::<Float32Array>()
        .ok_or_else(|| bad("action values are not f32".into()))?;
    let where_ = |i: usize| {
        let step = steps.is_valid(i).then(|| steps.value(i).to_string());
        format!(
            "episode {} step {}",
            if ids.is_valid(i) { ids.value(i) } else { "?" },
            step.as_deref().unwrap_or("?")
        )
    };
    let planes = crate::model::vae::COLOUR_PLANES + action_dim;
    let mut out = vec![0.0f32; batch.num_rows() * side * side * planes];
    out.par_chunks_mut(side * side * planes)
        .enumerate()
        .try_for_each(|(i, row)| {
            if bytes.is_null(i) || actions.is_null(i) {
                return Err(bad(format!(
                    "{}: the picture or the action is NULL",
                    where_(i)
                )));
            }
            let action = &values.values()[(actions.offset() + i) * action_dim..][..action_dim];
            if let Some(v) = action.iter().find(|v| !v.is_finite()) {
                return Err(bad(format!(
                    "{}: action value {v} is not finite",
                    where_(i)
                )));
            }
            let rgb = decode_picture(bytes.value(i), side).map_err(|e| {
                bad(format!(
                    "{}: cannot decode the {camera} picture: {e}",
                    where_(i)
                ))
            })?;
            for (p, px) in rgb.pixels().zip(row.chunks_exact_mut(planes)) {
                let (colour, act) = px.split_at_mut(crate::model::vae::COLOUR_PLANES);
                for (v, c) in colour.iter_mut().zip(p.0) {
                    *v = c as f32 / u8::MAX as f32;
                }
                act.copy_from_slice(action);
            }
            Ok(())
        })?;
    Ok(out)
}

/// The values of column `name` of `batch`, row after row, when it is a list of exactly `width`
/// f32 per row with no NULL list; the error says which of these it is not.
pub fn float_rows<'a>(
    batch: &'a RecordBatch,
    name: &str,
    width: usize,
) -> Result<&'a [f32], String> {
    let list = batch
        .column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<FixedSizeListArray>())
        .filter(|l| l.value_length() as usize == width && l.null_count() == 0)
        .ok_or_else(|| format!("column {name:?} is not a list of {width} floats without NULLs"))?;
    let values = list
        .values()
        .as_any()
        .downcast_ref::<Float32Array>()
        .ok_or_else(|| format!("{name:?} values are not f32"))?;
    Ok(&values.values()[list.offset() * width..][..list.len() * width])
}

/// An encoded picture as `side x side` RGB: decoded, then resized with a bilinear filter.
/// Every model that reads pictures (Behavior Retrieval's VAE, the policies in training and in
/// closed-loop evaluation) resizes through [`resize_picture`], so they see the same pixels.
pub fn decode_picture(bytes: &[u8], side: usize) -> Result<image::RgbImage, image::ImageError> {
    Ok(resize_picture(image::load_from_memory(bytes)?, side))
}

/// A picture resized to `side x side` RGB with a bilinear filter.
pub fn resize_picture(img: image::DynamicImage, side: usize) -> image::RgbImage {
    img.resize_exact(
        side as u32,
        side as u32,
        image::imageops::FilterType::Triangle,
    )
    .to_rgb8()
}

impl InputFile {
    /// A file of `root` as its listing gives it: no camera or field size, footer not read yet.
    pub fn listed(root: &Root, info: ObjectInfo, dataset: &str, unit: &str) -> Self {
        InputFile {
            dataset: dataset.to_string(),
            unit: unit.to_string(),
            display: format!("{}/{}", root.display().trim_end_matches('/'), info.rel),
            info,
            camera: String::new(),
            height: 0,
            width: 0,
            row_groups: vec![],
        }
    }

    /// Opens the file for reading.
    pub fn reader(
        &self,
        root: &Root,
    ) -> Result<ParquetRecordBatchReaderBuilder<ParquetInput>, VaeDataError> {
        ParquetInput::reader(root, &self.info.rel, &self.display).map_err(VaeDataError::Bad)
    }

    /// Opens the file and records its row groups' sizes from the footer.
    pub(crate) fn read_footer(
        &mut self,
        root: &Root,
    ) -> Result<ParquetRecordBatchReaderBuilder<ParquetInput>, VaeDataError> {
        let builder = self.reader(root)?;
        self.row_groups = builder
            .metadata()
            .row_groups()
            .iter()
            .map(|g| g.num_rows() as usize)
            .collect();
        Ok(builder)
    }

    /// Reads `columns` of the given row groups (all when `None`), a batch at a time.
    pub fn read(
        &self,
        root: &Root,
        row_groups: Option<Vec<usize>>,
        columns: &[&str],
    ) -> Result<impl Iterator<Item = Result<RecordBatch, VaeDataError>>, VaeDataError> {
        let builder = self.reader(root)?;
        let schema = builder.schema().clone();
        let mut roots = Vec::new();
        for c in columns {
            roots.push(
                schema
                    .index_of(c)
                    .map_err(|_| VaeDataError::Bad(format!("{}: no column {c:?}", self.display)))?,
            );
        }
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        let mut builder = builder
            .with_projection(mask)
            .with_batch_size(READ_BATCH_ROWS);
        if let Some(g) = row_groups {
            builder = builder.with_row_groups(g);
        }
        let reader = builder
            .build()
            .map_err(|e| VaeDataError::Bad(format!("{}: {e}", self.display)))?;
        let display = self.display.clone();
        Ok(reader.map(move |b| b.map_err(|e| VaeDataError::Bad(format!("{display}: {e}")))))
    }
}

/// The files of `<table>/dataset=<name>/` for the chosen datasets (all when empty), sorted by
/// (dataset, unit), footers not read yet; `stage` is the command that writes the table, for
/// the message when it is missing.
fn list_parts(
    root: &Root,
    table: &'static str,
    stage: &'static str,
    datasets: &[String],
) -> Result<Vec<InputFile>, VaeDataError> {
    let mut files = Vec::new();
    let mut available = std::collections::BTreeSet::new();
    for info in root.list(table)? {
        let Some((d, u)) = layout::parse_table_part(table, &info.rel) else {
            continue;
        };
        available.insert(d.to_string());
        if !datasets.is_empty() && !datasets.iter().any(|x| x == d) {
            continue;
        }
        files.push(InputFile::listed(root, info.clone(), d, u));
    }
    if available.is_empty() {
        return Err(VaeDataError::Empty {
            root: root.display().to_string(),
            table,
            stage,
        });
    }
    for d in datasets {
        if !available.contains(d) {
            return Err(VaeDataError::NoDataset {
                root: root.display().to_string(),
                table,
                stage,
                dataset: d.clone(),
                available: available.iter().cloned().collect(),
            });
        }
    }
    files.sort_by(|a, b| (&a.dataset, &a.unit).cmp(&(&b.dataset, &b.unit)));
    Ok(files)
}

/// Every flows file of the chosen datasets (all when empty), sorted, with their footers read.
pub fn flow_files(root: &Root, datasets: &[String]) -> Result<Vec<InputFile>, VaeDataError> {
    let mut files = list_parts(root, layout::FLOWS, "flow", datasets)?;
    for f in &mut files {
        let builder = f.read_footer(root)?;
        let size = builder
            .schema()
            .metadata()
            .get(crate::schema::META_FLOW)
            .and_then(|m| {
                let v: serde_json::Value = serde_json::from_str(m).ok()?;
                // The stored grid (flows 1.1); a 1.0 file stores the field at its estimation
                // size.
                let side =
                    |stored: &str, estimated: &str| v.get(stored).unwrap_or(&v[estimated]).as_u64();
                Some((
                    side("stored_height", "height")? as usize,
                    side("stored_width", "width")? as usize,
                ))
            });
        (f.height, f.width) = size.ok_or_else(|| {
            VaeDataError::Bad(format!(
                "{}: no flow configuration ({} metadata) in the footer",
                f.display,
                crate::schema::META_FLOW
            ))
        })?;
    }
    Ok(files)
}

/// The `flow` column of a batch as f32 model inputs: each `pool x pool` block of the
/// `height x width x 2` stored field averaged (values stay in pixels of the resolution the
/// flow was estimated at).
pub fn field_inputs(
    batch: &RecordBatch,
    display: &str,
    height: usize,
    width: usize,
    pool: usize,
) -> Result<Vec<f32>, VaeDataError> {
    let bad = |m: String| VaeDataError::Bad(format!("{display}: {m}"));
    let col = batch
        .column_by_name("flow")
        .ok_or_else(|| bad("no column \"flow\"".into()))?;
    let list = col
        .as_any()
        .downcast_ref::<FixedSizeListArray>()
        .ok_or_else(|| {
            bad(format!(
                "column \"flow\" is {}, not a fixed-size list",
                col.data_type()
            ))
        })?;
    let len = 2 * height * width;
    if list.value_length() as usize != len {
        return Err(bad(format!(
            "flow fields hold {} values, the footer's {width}x{height} size needs {len}",
            list.value_length()
        )));
    }
    if list.null_count() > 0 {
        return Err(bad("a flow field is NULL".into()));
    }
    let values = list.values();
    let start = list.offset() * len;
    let n = list.len();
    let raw: Vec<f32> = match values.data_type() {
        DataType::Float32 => values
            .as_any()
            .downcast_ref::<Float32Array>()
            .ok_or_else(|| bad("flow values are not f32".into()))?
            .values()[start..start + n * len]
            .to_vec(),
        DataType::Float16 => values
            .as_any()
            .downcast_ref::<Float16Array>()
            .ok_or_else(|| bad("flow values are not f16".into()))?
            .values()[start..start + n * len]
            .iter()
            .map(|v| v.to_f32())
            .collect(),
        other => return Err(bad(format!("flow values are {other}, not f16 or f32"))),
    };
    if let Some(i) = raw.iter().position(|v| !v.is_finite()) {
        return Err(bad(format!(
            "row {}: flow value {} is not finite",
            i / len,
            raw[i]
        )));
    }
    Ok(pool_fields(&raw, n, height, width, pool))
}

pub use crate::flow::pool::pool_fields;

/// True when the episode belongs to the validation split: a hash of its key, independent of
/// the seed and of where the episode sits in the files.
pub fn is_validation(dataset: &str, split: &str, episode_id: &str, fraction: f64) -> bool {
    let h = Sha256::digest(format!("{dataset}\u{1f}{split}\u{1f}{episode_id}").as_bytes());
    let mut b = [0u8; 8];
    b.copy_from_slice(&h[..8]);
    (u64::from_le_bytes(b) as f64) < fraction * u64::MAX as f64
}

/// A row group of the flows table and which of its rows train.
#[derive(Debug, Clone)]
struct Group {
    file: usize,
    index: usize,
    /// Per row: true for training, false for validation.
    train: Vec<bool>,
    train_rows: usize,
}

/// A window of one epoch's row-group order, loaded together.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Chunk {
    epoch: u64,
    /// Positions `[start, end)` in the epoch's order.
    start: usize,
    end: usize,
    /// First training step served by this chunk.
    first_step: u64,
    steps: u64,
    train_rows: usize,
}

/// The loaded training rows of one chunk.
struct Loaded {
    chunk: usize,
    rows: Vec<f32>,
    order: Vec<usize>,
}

/// How the training stream is shaped.
#[derive(Debug, Clone)]
pub struct StreamConfig {
    pub seed: u64,
    pub batch: usize,
    /// Most training rows held at once.
    pub buffer_rows: usize,
    pub source: InputSource,
    /// Share of episodes held out for validation.
    pub val_fraction: f64,
    /// Most validation rows kept.
    pub val_rows: usize,
}

/// The train/validation data of a VAE run.
pub struct TrainData {
    root: Root,
    pub files: Vec<InputFile>,
    groups: Vec<Group>,
    cfg: StreamConfig,
    chunks: Vec<Chunk>,
    loaded: Option<Loaded>,
    /// Values of one model input.
    pub input_len: usize,
}

impl TrainData {
    /// Reads the footers and key columns of `files` (all of one field size) and splits the
    /// episodes.
    pub fn new(
        root: &Root,
        files: Vec<InputFile>,
        cfg: StreamConfig,
    ) -> Result<Self, VaeDataError> {
        let (height, width) = match files.first() {
            Some(f) => (f.height, f.width),
            None => {
                return Err(VaeDataError::Empty {
                    root: root.display().to_string(),
                    table: layout::FLOWS,
                    stage: "flow",
                })
            }
        };
        if let Some(f) = files
            .iter()
            .find(|f| (f.height, f.width) != (height, width))
        {
            return Err(VaeDataError::Bad(format!(
                "{}: flows are {}x{}, but {} has {width}x{height}; train on datasets of one flow size (--dataset)",
                f.display, f.width, f.height, files[0].display
            )));
        }
        let mut groups = Vec::new();
        for (fi, f) in files.iter().enumerate() {
            // Batches may span row groups: read the file's flags, then cut them by group.
            let mut flags = Vec::new();
            for batch in f.read(root, None, &["split", "episode_id"])? {
                let b = batch?;
                let split = string_column(&b, "split", &f.display)?;
                let ids = string_column(&b, "episode_id", &f.display)?;
                for i in 0..b.num_rows() {
                    flags.push(!is_validation(
                        &f.dataset,
                        split.value(i),
                        ids.value(i),
                        cfg.val_fraction,
                    ));
                }
            }
            let total: usize = f.row_groups.iter().sum();
            if flags.len() != total {
                return Err(VaeDataError::Bad(format!(
                    "{}: {} rows read, the footer lists {total}",
                    f.display,
                    flags.len()
                )));
            }
            let mut start = 0;
            for (gi, &n) in f.row_groups.iter().enumerate() {
                let train = flags[start..start + n].to_vec();
                start += n;
                let train_rows = train.iter().filter(|t| **t).count();
                groups.push(Group {
                    file: fi,
                    index: gi,
                    train,
                    train_rows,
                });
            }
        }
        if groups.iter().all(|g| g.train_rows == 0) {
            return Err(VaeDataError::Bad(format!(
                "{}: no training rows (every episode fell in the validation split)",
                root.display()
            )));
        }
        Ok(TrainData {
            root: root.clone(),
            input_len: cfg.source.input_len(&files[0]),
            files,
            groups,
            cfg,
            chunks: Vec::new(),
            loaded: None,
        })
    }

    /// Training rows in the whole table.
    pub fn train_rows(&self) -> usize {
        self.groups.iter().map(|g| g.train_rows).sum()
    }

    fn epoch_order(&self, epoch: u64) -> Vec<usize> {
        rng::permutation(self.cfg.seed, STREAM_EPOCH + epoch, self.groups.len())
    }

    /// Plans chunks (from the footers alone) until one covers `step`; returns its index.
    fn chunk_of(&mut self, step: u64) -> usize {
        if let Some(i) = self
            .chunks
            .iter()
            .position(|c| step < c.first_step + c.steps)
        {
            return i;
        }
        let mut order_epoch = u64::MAX;
        let mut order = Vec::new();
        loop {
            let (epoch, start, first_step) = match self.chunks.last() {
                None => (0, 0, 0),
                Some(c) if c.end == self.groups.len() => (c.epoch + 1, 0, c.first_step + c.steps),
                Some(c) => (c.epoch, c.end, c.first_step + c.steps),
            };
            if order_epoch != epoch {
                order = self.epoch_order(epoch);
                order_epoch = epoch;
            }
            let (mut end, mut rows) = (start, 0);
            while end < order.len() {
                let r = self.groups[order[end]].train_rows;
                if rows > 0 && rows + r > self.cfg.buffer_rows {
                    break;
                }
                rows += r;
                end += 1;
            }
            let steps = if rows == 0 {
                0
            } else {
                (rows / self.cfg.batch).max(1) as u64
            };
            self.chunks.push(Chunk {
                epoch,
                start,
                end,
                first_step,
                steps,
                train_rows: rows,
            });
            if step < first_step + steps {
                return self.chunks.len() - 1;
            }
        }
    }

    fn load(&mut self, chunk: usize) -> Result<(), VaeDataError> {
        if self.loaded.as_ref().is_some_and(|l| l.chunk == chunk) {
            return Ok(());
        }
        self.loaded = None;
        let c = self.chunks[chunk];
        let order = self.epoch_order(c.epoch);
        let mut rows = Vec::with_capacity(c.train_rows * self.input_len);
        for &g in &order[c.start..c.end] {
            let group = self.groups[g].clone();
            let inputs = self.group_inputs(&group)?;
            for (i, train) in group.train.iter().enumerate() {
                if *train {
                    rows.extend_from_slice(&inputs[i * self.input_len..][..self.input_len]);
                }
            }
        }
        let order = rng::permutation(self.cfg.seed, STREAM_CHUNK + chunk as u64, c.train_rows);
        self.loaded = Some(Loaded { chunk, rows, order });
        Ok(())
    }

    /// Every row of a row group as raw model inputs.
    fn group_inputs(&self, g: &Group) -> Result<Vec<f32>, VaeDataError> {
        let f = &self.files[g.file];
        let mut out = Vec::with_capacity(g.train.len() * self.input_len);
        for b in f.read(&self.root, Some(vec![g.index]), &self.cfg.source.columns(f))? {
            out.extend(self.cfg.source.inputs(&b?, f)?);
        }
        if out.len() != g.train.len() * self.input_len {
            return Err(VaeDataError::Bad(format!(
                "{}: row group {} changed while training read it",
                f.display, g.index
            )));
        }
        Ok(out)
    }

    /// The training batch of `step` (`batch x input_len` pooled pixels, unscaled).
    pub fn batch(&mut self, step: u64) -> Result<Vec<f32>, VaeDataError> {
        let ci = self.chunk_of(step);
        self.load(ci)?;
        let c = self.chunks[ci];
        let l = self
            .loaded
            .as_ref()
            .ok_or_else(|| VaeDataError::Bad("internal: chunk not loaded".into()))?;
        let j = (step - c.first_step) as usize;
        let mut out = Vec::with_capacity(self.cfg.batch * self.input_len);
        for i in 0..self.cfg.batch {
            let r = l.order[(j * self.cfg.batch + i) % c.train_rows];
            out.extend_from_slice(&l.rows[r * self.input_len..][..self.input_len]);
        }
        Ok(out)
    }

    /// The first chunk's training rows, for the input statistics (scale and mean field).
    pub fn first_chunk_rows(&mut self) -> Result<(usize, &[f32]), VaeDataError> {
        let ci = self.chunk_of(0);
        self.load(ci)?;
        let l = self
            .loaded
            .as_ref()
            .ok_or_else(|| VaeDataError::Bad("internal: chunk not loaded".into()))?;
        Ok((l.order.len(), &l.rows))
    }

    /// Up to `val_rows` validation rows, from row groups in a fixed (seed-independent) order.
    pub fn validation(&self) -> Result<Vec<f32>, VaeDataError> {
        let mut out = Vec::new();
        let order = rng::permutation(VALIDATION_ORDER_SEED, 0, self.groups.len());
        let mut n = 0;
        for &gi in &order {
            let g = &self.groups[gi];
            if g.train_rows == g.train.len() {
                continue;
            }
            let inputs = self.group_inputs(g)?;
            for (i, train) in g.train.iter().enumerate() {
                if !*train && n < self.cfg.val_rows {
                    out.extend_from_slice(&inputs[i * self.input_len..][..self.input_len]);
                    n += 1;
                }
            }
            if n >= self.cfg.val_rows {
                break;
            }
        }
        Ok(out)
    }
}

pub(crate) fn string_column<'a>(
    b: &'a RecordBatch,
    name: &str,
    display: &str,
) -> Result<&'a StringArray, VaeDataError> {
    let c = b
        .column_by_name(name)
        .ok_or_else(|| VaeDataError::Bad(format!("{display}: no column {name:?}")))?;
    let s = c
        .as_any()
        .downcast_ref::<StringArray>()
        .ok_or_else(|| VaeDataError::Bad(format!("{display}: column {name:?} is not a string")))?;
    if s.null_count() > 0 {
        return Err(VaeDataError::Bad(format!(
            "{display}: column {name:?} has NULLs"
        )));
    }
    Ok(s)
}

/// The value layout of one policy-sample row as training reads it (the rows `policy-samples`
/// writes; their schema and encoding are that stage's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SampleLayout {
    pub image_side: usize,
    pub flow_side: usize,
    pub chunk: usize,
    pub action_dim: usize,
    /// 0 when the frames have no `state`.
    pub state_dim: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32, rgb: [u8; 3]) -> Vec<u8> {
        let img = image::RgbImage::from_pixel(w, h, image::Rgb(rgb));
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png)
            .expect("png");
        out.into_inner()
    }

    fn frames_batch(pictures: Vec<Vec<u8>>, actions: Vec<f32>) -> RecordBatch {
        use arrow::array::{ArrayRef, BinaryArray};
        use arrow::datatypes::{Field, Fields};
        use std::sync::Arc;
        let n = pictures.len();
        let bytes: ArrayRef = Arc::new(BinaryArray::from_iter_values(pictures));
        let cam = StructArray::new(
            Fields::from(vec![Field::new("bytes", DataType::Binary, false)]),
            vec![bytes],
            None,
        );
        let action = FixedSizeListArray::try_new(
            Arc::new(Field::new_list_field(DataType::Float32, true)),
            2,
            Arc::new(Float32Array::from(actions)),
            None,
        )
        .expect("actions");
        RecordBatch::try_from_iter(vec![
            (
                "episode_id",
                Arc::new(StringArray::from(vec!["e"; n])) as ArrayRef,
            ),
            (
                "step",
                Arc::new(UInt32Array::from((0..n as u32).collect::<Vec<_>>())) as ArrayRef,
            ),
            ("cam", Arc::new(cam) as ArrayRef),
            ("action", Arc::new(action) as ArrayRef),
        ])
        .expect("batch")
    }

    #[test]
    fn image_action_inputs_resize_pictures_and_repeat_the_action_per_pixel() {
        let b = frames_batch(
            vec![png(8, 6, [255, 0, 51]), png(3, 3, [0, 255, 0])],
            vec![0.25, -1.0, 2.0, 3.0],
        );
        let x = image_action_inputs(&b, "f.parquet", "cam", 4, 2).expect("inputs");
        assert_eq!(x.len(), 2 * 4 * 4 * 5);
        let first = &x[..5];
        assert_eq!(first, &[1.0, 0.0, 0.2, 0.25, -1.0]);
        assert!(x[..80].chunks(5).all(|p| p == first));
        assert!(x[80..].chunks(5).all(|p| p == [0.0, 1.0, 0.0, 2.0, 3.0]));
        // A picture that does not decode names the file, episode and step.
        let bad = frames_batch(
            vec![png(2, 2, [0; 3]), b"not a picture".to_vec()],
            vec![0.0; 4],
        );
        let err = image_action_inputs(&bad, "f.parquet", "cam", 4, 2)
            .expect_err("bad picture")
            .to_string();
        assert!(
            err.contains("f.parquet") && err.contains("episode e step 1") && err.contains("cam"),
            "{err}"
        );
    }

    /// Writes `frames/dataset=<dataset>/part-0.parquet` with one row, a camera column named
    /// `camera` and an action of `action_dim` values.
    fn frames_file(root: &std::path::Path, dataset: &str, camera: &str, action_dim: usize) {
        use arrow::array::{ArrayRef, BinaryArray};
        use arrow::datatypes::{Field, Schema};
        use std::sync::Arc;
        let image = StructArray::new(
            crate::schema::image_fields(),
            vec![
                Arc::new(BinaryArray::from_iter_values([png(2, 2, [9, 9, 9])])) as ArrayRef,
                Arc::new(StringArray::from(vec!["png"])),
                Arc::new(UInt32Array::from(vec![2])),
                Arc::new(UInt32Array::from(vec![2])),
            ],
            None,
        );
        let item = Arc::new(Field::new_list_field(DataType::Float32, true));
        let action = FixedSizeListArray::try_new(
            item.clone(),
            action_dim as i32,
            Arc::new(Float32Array::from(vec![0.5; action_dim])),
            None,
        )
        .expect("action");
        let schema = Arc::new(Schema::new(vec![
            Field::new("split", DataType::Utf8, false),
            Field::new("episode_id", DataType::Utf8, false),
            Field::new("step", DataType::UInt32, false),
            Field::new(camera, crate::schema::image_type(), false),
            Field::new("action", action.data_type().clone(), false),
        ]));
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(StringArray::from(vec!["train"])),
                Arc::new(StringArray::from(vec!["e#0"])),
                Arc::new(UInt32Array::from(vec![0])),
                Arc::new(image),
                Arc::new(action),
            ],
        )
        .expect("batch");
        let path = root.join(layout::table_part(layout::FRAMES, dataset, "0"));
        std::fs::create_dir_all(path.parent().expect("folder")).expect("mkdir");
        crate::store::parquet::write_local_file(&path, &schema, &[batch]).expect("write");
    }

    #[test]
    fn frames_inputs_take_each_files_primary_camera_and_check_the_action_width() {
        let tmp = tempfile::tempdir().expect("tmp");
        frames_file(tmp.path(), "bridge", "image_0", 2);
        frames_file(tmp.path(), "droid", "exterior_image_1_left", 2);
        let root = Root::open(tmp.path().to_str().expect("utf-8")).expect("root");
        let f = frame_files(&root, &[], None).expect("frames");
        let cams: Vec<&str> = f.files.iter().map(|x| x.camera.as_str()).collect();
        assert_eq!(cams, ["image_0", "exterior_image_1_left"]);
        assert_eq!(f.action_dim, 2);
        let err = frame_files(&root, &[], Some("image_0"))
            .expect_err("droid has no image_0")
            .to_string();
        assert!(
            err.contains("dataset=droid") && err.contains("exterior_image_1_left"),
            "{err}"
        );
        frames_file(tmp.path(), "other", "image_0", 3);
        let err = frame_files(&root, &[], None)
            .expect_err("widths differ")
            .to_string();
        assert!(err.contains("3 dimensions"), "{err}");
        assert_eq!(
            frame_files(&root, &["bridge".into(), "droid".into()], None)
                .expect("two datasets")
                .files
                .len(),
            2
        );
    }

    #[test]
    fn validation_split_is_stable_and_near_its_fraction() {
        let n = (0..10_000)
            .filter(|i| is_validation("d", "train", &format!("ep{i}"), 0.1))
            .count();
        assert!((900..1100).contains(&n), "{n}");
        assert_eq!(
            is_validation("d", "train", "ep1", 0.1),
            is_validation("d", "train", "ep1", 0.1)
        );
    }

    #[test]
    fn flow_paths_parse() {
        assert_eq!(
            layout::parse_table_part(layout::FLOWS, "flows/dataset=a/part-x.parquet"),
            Some(("a", "x"))
        );
        assert_eq!(
            layout::parse_table_part(layout::FLOWS, "flows/dataset=a/.part-x.parquet.staging-1"),
            None
        );
    }
}
