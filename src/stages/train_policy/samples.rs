//! A policy's training samples, prepared from a retrieval manifest and the frames and flows it
//! points to: the `policy-samples` stage.
//!
//! Training reads every sample many times, and a sample needs three tables (the picture from
//! `frames`, the action chunk `a_{t:t+k}` from the episode's later `frames` rows, the flow
//! field from `flows`). Decoding and joining them once, into small Parquet files that training
//! streams like any table, keeps training's memory bounded (the VAE's chunked stream,
//! [`crate::input::TrainData`]) and its steps free of JPEG decoding.
//!
//! One job unit per frames file of the manifest's datasets (resumable, incremental like every
//! stage). A unit writes `policy_samples/<samples-id>/role=<role>/dataset=<name>/part-<unit>.parquet`
//! for each role it holds, `samples-id` a hash of the manifest file and the sample options,
//! so policies trained on the same manifest at the same sizes share their samples.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, StringArray, UInt32Array,
};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::input::{
    decode_picture, field_inputs, flow_files, frame_files, state_width, string_column, InputFile,
    VaeDataError,
};
use crate::job::{
    InputFingerprint, JobError, OutputFile, Stage, Unit, UnitContext, UnitFailure, UnitOutcome,
    UnitSpec,
};
use crate::model::vae::COLOUR_PLANES;
use crate::store::parquet::TableWriter;
use crate::store::{layout, ObjectInfo, Root};

/// Stage name, the ledger folder.
pub const STAGE: &str = "policy-samples";
/// Top-level folder of prepared samples.
pub const SAMPLES: &str = "policy_samples";
/// Footer key of a samples file's [`SampleOptions`] and widths.
pub const META_SAMPLES: &str = "flowret.policy_samples";
/// Rows per row group of a samples file: the unit the training stream shuffles and loads.
const SAMPLE_ROW_GROUP: usize = 256;
/// Bumped when the samples for the same inputs and options change.
const SAMPLES_VERSION: u32 = 1;

/// Errors preparing samples.
#[derive(Debug, thiserror::Error)]
pub enum PolicyDataError {
    #[error(transparent)]
    Data(#[from] VaeDataError),
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    #[error(transparent)]
    Manifest(#[from] crate::records::manifest::ManifestError),
    /// A manifest, frames or flows file that does not hold what training needs; the message
    /// names the file and the row.
    #[error("{0}")]
    Bad(String),
}

/// A manifest row's role (the manifest record's).
pub use crate::records::manifest::Role as SampleRole;

crate::choice_enum! {
    /// How retrieved samples are drawn in training.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum Weighting {
        /// Every retrieved frame as likely as any other.
        Uniform = "uniform",
        /// Retrieved frames in proportion to the manifest's `weight` column (the density ratio of
        /// the density-ratio cut): each is prepared as many times as systematic resampling of the
        /// weights gives it, so a uniform draw over the samples is a weighted draw over the frames.
        Manifest = "manifest",
    }
    default Uniform;
}

impl Weighting {
    fn is_uniform(&self) -> bool {
        *self == Weighting::Uniform
    }
}

/// How samples are cut: part of the samples' identity.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SampleOptions {
    /// Camera (default: each frames file's primary camera).
    pub camera: Option<String>,
    pub image_side: usize,
    pub flow_side: usize,
    /// Actions per sample, padded with the episode's last action.
    pub chunk: usize,
    /// Roles to prepare.
    pub roles: Vec<SampleRole>,
    /// How retrieved rows are drawn. Left out of the identity when uniform, so samples
    /// prepared before weighting existed keep their id.
    #[serde(default, skip_serializing_if = "Weighting::is_uniform")]
    pub weighting: Weighting,
}

pub use crate::input::SampleLayout;

impl SampleLayout {
    /// Values of the picture (`side x side x 3`, in `[0, 1]`).
    pub fn picture_len(&self) -> usize {
        self.image_side * self.image_side * COLOUR_PLANES
    }

    /// Values of the flow field (`flow_side x flow_side x 2`, pixels of the stored field).
    pub fn flow_len(&self) -> usize {
        self.flow_side * self.flow_side * 2
    }

    /// Values of the action chunk.
    pub fn actions_len(&self) -> usize {
        self.chunk * self.action_dim
    }

    /// Values of one row: picture, flow, actions, state.
    pub fn row_len(&self) -> usize {
        self.picture_len() + self.flow_len() + self.actions_len() + self.state_dim
    }

    /// The columns [`SampleLayout::rows`] reads.
    pub fn columns(&self) -> Vec<&'static str> {
        let mut c = vec!["pixels", "flow", "actions"];
        if self.state_dim > 0 {
            c.push("state");
        }
        c
    }

    /// The file's schema for this layout.
    pub fn schema(&self, options: &SampleOptions) -> Arc<Schema> {
        let mut fields = vec![
            Field::new("dataset", DataType::Utf8, false),
            Field::new("split", DataType::Utf8, false),
            Field::new("episode_id", DataType::Utf8, false),
            Field::new("step", DataType::UInt32, false),
            Field::new("pixels", DataType::Binary, false),
            Field::new("flow", crate::schema::vector_type(self.flow_len()), false),
            Field::new(
                "actions",
                crate::schema::vector_type(self.actions_len()),
                false,
            ),
        ];
        if self.state_dim > 0 {
            fields.push(Field::new(
                "state",
                crate::schema::vector_type(self.state_dim),
                false,
            ));
        }
        let mut meta = crate::schema::table_metadata(SAMPLES);
        meta.insert(
            META_SAMPLES.into(),
            serde_json::json!({ "layout": self, "options": options }).to_string(),
        );
        Arc::new(Schema::new_with_metadata(fields, meta))
    }

    /// Every row of a samples batch as `row_len` values.
    pub fn rows(&self, batch: &RecordBatch, display: &str) -> Result<Vec<f32>, VaeDataError> {
        let bad = |m: String| VaeDataError::Bad(format!("{display}: {m}"));
        let pixels = batch
            .column_by_name("pixels")
            .and_then(|c| c.as_any().downcast_ref::<BinaryArray>())
            .ok_or_else(|| bad("no binary \"pixels\" column".into()))?;
        let flow = floats(batch, "flow", self.flow_len(), display)?;
        let actions = floats(batch, "actions", self.actions_len(), display)?;
        let state = if self.state_dim > 0 {
            floats(batch, "state", self.state_dim, display)?
        } else {
            &[]
        };
        let mut out = Vec::with_capacity(batch.num_rows() * self.row_len());
        for i in 0..batch.num_rows() {
            let px = pixels.value(i);
            if px.len() != self.picture_len() {
                return Err(bad(format!(
                    "row {i}: {} picture bytes, the layout needs {}",
                    px.len(),
                    self.picture_len()
                )));
            }
            out.extend(px.iter().map(|v| *v as f32 / u8::MAX as f32));
            out.extend_from_slice(&flow[i * self.flow_len()..][..self.flow_len()]);
            out.extend_from_slice(&actions[i * self.actions_len()..][..self.actions_len()]);
            out.extend_from_slice(&state[i * self.state_dim..][..self.state_dim]);
        }
        Ok(out)
    }
}

/// An episode's key within a dataset: `(split, episode_id)`.
pub type EpisodeKey = (String, String);

/// A frame's key within a dataset: `(split, episode_id, step)`.
type FrameKey = (String, String, u32);

/// Per dataset, per episode: the manifest's steps, their role and their weight.
pub type ManifestRows = BTreeMap<String, HashMap<EpisodeKey, Vec<(u32, SampleRole, f64)>>>;

/// The manifest of a retrieval run, reduced to what sampling needs.
#[derive(Debug, Clone)]
pub struct Manifest {
    pub run: String,
    pub method: String,
    pub info: ObjectInfo,
    /// Per dataset, per episode: the manifest's steps and their role.
    pub rows: ManifestRows,
    /// Rows per role.
    pub counts: BTreeMap<SampleRole, usize>,
}

impl Manifest {
    /// Reads `retrievals/<run>/manifest.parquet` ([`crate::records::manifest::read`]).
    pub fn read(root: &Root, run: &str) -> Result<Self, PolicyDataError> {
        let file = crate::records::manifest::read(root, run)?;
        let mut rows = ManifestRows::new();
        let mut counts = BTreeMap::new();
        for r in file.rows {
            *counts.entry(r.role).or_insert(0) += 1;
            rows.entry(r.dataset)
                .or_default()
                .entry((r.split, r.episode_id))
                .or_default()
                .push((r.step, r.role, r.weight));
        }
        Ok(Manifest {
            run: run.to_string(),
            method: file.method,
            info: file.info,
            rows,
            counts,
        })
    }
}

/// The prepared samples of one role: their files (footers read) and layout.
pub struct PreparedSamples {
    pub files: Vec<InputFile>,
    pub layout: Option<SampleLayout>,
}

/// The `policy-samples` job for one manifest and sample options.
pub struct SampleStage {
    root: Root,
    manifest: Manifest,
    options: SampleOptions,
    frames: Vec<InputFile>,
    flows: HashMap<(String, String), InputFile>,
    layout: SampleLayout,
    camera: (String, usize, usize),
    id: String,
    /// With `--weighting manifest`: how many times each retrieved frame is prepared.
    copies: Option<HashMap<(String, String, String, u32), u32>>,
}

impl SampleStage {
    /// Reads the manifest and lists the frames and flows files of its datasets.
    pub fn new(root: &Root, run: &str, options: SampleOptions) -> Result<Self, PolicyDataError> {
        let manifest = Manifest::read(root, run)?;
        let datasets: Vec<String> = manifest.rows.keys().cloned().collect();
        if datasets.is_empty() {
            return Err(PolicyDataError::Bad(format!(
                "{}: the manifest of run {run:?} has no rows",
                root.display()
            )));
        }
        let frames = frame_files(root, &datasets, options.camera.as_deref())?;
        let flows: HashMap<(String, String), InputFile> = flow_files(root, &datasets)?
            .into_iter()
            .map(|f| ((f.dataset.clone(), f.unit.clone()), f))
            .collect();
        // The flow field must pool evenly to the decoder's side.
        for f in flows.values() {
            if f.height != f.width
                || !f.height.is_multiple_of(options.flow_side)
                || f.height < options.flow_side
            {
                return Err(PolicyDataError::Bad(format!(
                    "{}: {}x{} flow fields do not pool evenly to the policy's {}x{} flow (set --flow-side to a divisor of the side)",
                    f.display, f.width, f.height, options.flow_side, options.flow_side
                )));
            }
        }
        let state_dim = state_width(root, &frames.files)?;
        let camera = match frames.files.first() {
            Some(f) => picture_size(root, f)?,
            None => (String::new(), 0, 0),
        };
        let layout = SampleLayout {
            image_side: options.image_side,
            flow_side: options.flow_side,
            chunk: options.chunk,
            action_dim: frames.action_dim,
            state_dim,
        };
        let mut h = Sha256::new();
        h.update(
            serde_json::json!({
                "version": SAMPLES_VERSION,
                "run": run,
                "manifest": [manifest.info.size, &manifest.info.version],
                "options": options,
            })
            .to_string(),
        );
        let id = hex::encode(&h.finalize()[..8]);
        let copies = match options.weighting {
            Weighting::Uniform => None,
            Weighting::Manifest => Some(
                retrieved_copies(&manifest)
                    .map_err(|m| PolicyDataError::Bad(format!("{}: {m}", manifest.info.rel)))?,
            ),
        };
        Ok(SampleStage {
            root: root.clone(),
            manifest,
            options,
            frames: frames.files,
            flows,
            layout,
            camera,
            id,
            copies,
        })
    }

    /// The samples' id (their folder under `policy_samples/`).
    pub fn id(&self) -> &str {
        &self.id
    }

    /// The manifest the samples come from.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The sample layout.
    pub fn layout(&self) -> SampleLayout {
        self.layout
    }

    /// The camera the samples' pictures come from (the first frames file's), with its stored
    /// picture size (height, width).
    pub fn camera(&self) -> (String, usize, usize) {
        self.camera.clone()
    }

    fn part(&self, role: SampleRole, dataset: &str, unit: &str) -> String {
        format!(
            "{SAMPLES}/{}/role={}/{}",
            self.id,
            role.name(),
            layout::table_part("", dataset, unit).trim_start_matches('/')
        )
    }

    /// The committed samples of `role`, footers read.
    pub fn prepared(&self, role: SampleRole) -> Result<PreparedSamples, PolicyDataError> {
        let prefix = format!("{SAMPLES}/{}/role={}", self.id, role.name());
        let mut files = Vec::new();
        for info in self.root.list(&prefix)? {
            let name = info.rel.rsplit('/').next().unwrap_or_default();
            if !layout::is_table_file(name) {
                continue;
            }
            let unit = info.rel.clone();
            let mut f = InputFile::listed(&self.root, info, "", &unit);
            f.read_footer(&self.root)?;
            files.push(f);
        }
        files.sort_by(|a, b| a.info.rel.cmp(&b.info.rel));
        Ok(PreparedSamples {
            layout: (!files.is_empty()).then_some(self.layout),
            files,
        })
    }

    fn prepare(&self, frames: &InputFile) -> Result<UnitOutcome, PolicyDataError> {
        let Some(wanted) = self.manifest.rows.get(&frames.dataset) else {
            return Ok(UnitOutcome::default());
        };
        let roles = &self.options.roles;
        let l = self.layout;
        let bad = |m: String| PolicyDataError::Bad(format!("{}: {m}", frames.display));
        // Per episode of this file: every step's action; for wanted steps, the picture and state.
        let mut actions: HashMap<EpisodeKey, Vec<(u32, Vec<f32>)>> = HashMap::new();
        let mut found: BTreeMap<FrameKey, (SampleRole, Vec<u8>, Vec<f32>)> = BTreeMap::new();
        let mut cols = vec![
            "split",
            "episode_id",
            "step",
            "action",
            frames.camera.as_str(),
        ];
        if l.state_dim > 0 {
            cols.push("state");
        }
        for b in frames.read(&self.root, None, &cols)? {
            let b = b?;
            let split = string_column(&b, "split", &frames.display)?;
            let ep = string_column(&b, "episode_id", &frames.display)?;
            let step = b
                .column_by_name("step")
                .and_then(|c| c.as_any().downcast_ref::<UInt32Array>())
                .ok_or_else(|| bad("no u32 column \"step\"".into()))?;
            let act = floats(&b, "action", l.action_dim, &frames.display)?;
            let state = if l.state_dim > 0 {
                Some(floats(&b, "state", l.state_dim, &frames.display)?)
            } else {
                None
            };
            let bytes = b
                .column_by_name(&frames.camera)
                .and_then(|c| c.as_any().downcast_ref::<arrow::array::StructArray>())
                .and_then(|s| s.column_by_name("bytes"))
                .and_then(|c| c.as_any().downcast_ref::<BinaryArray>())
                .ok_or_else(|| bad(format!("column {:?} is not an image column", frames.camera)))?;
            let mut todo = Vec::new();
            for i in 0..b.num_rows() {
                let key = (split.value(i).to_string(), ep.value(i).to_string());
                let a = &act[i * l.action_dim..][..l.action_dim];
                if let Some(v) = a.iter().find(|v| !v.is_finite()) {
                    return Err(bad(format!(
                        "episode {} step {}: action value {v} is not finite",
                        key.1,
                        step.value(i)
                    )));
                }
                let role = wanted.get(&key).and_then(|steps| {
                    steps
                        .iter()
                        .find(|(s, r, _)| *s == step.value(i) && roles.contains(r))
                        .map(|(_, r, _)| *r)
                });
                if let Some(r) = role {
                    todo.push((i, key.clone(), r));
                }
                actions
                    .entry(key)
                    .or_default()
                    .push((step.value(i), a.to_vec()));
            }
            let decoded: Vec<Vec<u8>> = todo
                .par_iter()
                .map(|(i, key, _)| {
                    decode_picture(bytes.value(*i), l.image_side)
                        .map(|p| p.into_raw())
                        .map_err(|e| {
                            bad(format!(
                                "episode {} step {}: cannot decode the {} picture: {e}",
                                key.1,
                                step.value(*i),
                                frames.camera
                            ))
                        })
                })
                .collect::<Result<_, _>>()?;
            for ((i, key, r), px) in todo.into_iter().zip(decoded) {
                let s = state
                    .map(|s| s[i * l.state_dim..][..l.state_dim].to_vec())
                    .unwrap_or_default();
                found.insert((key.0, key.1, step.value(i)), (r, px, s));
            }
        }
        if found.is_empty() {
            return Ok(UnitOutcome::default());
        }
        // The flow field of every wanted frame, pooled to the decoder's side.
        let flows = self
            .flows
            .get(&(frames.dataset.clone(), frames.unit.clone()))
            .ok_or_else(|| {
                bad("has manifest rows but no flows file (run `flowret flow`)".to_string())
            })?;
        let pool = flows.height / l.flow_side;
        let mut fields: HashMap<FrameKey, Vec<f32>> = HashMap::new();
        for b in flows.read(&self.root, None, &["split", "episode_id", "step", "flow"])? {
            let b = b?;
            let split = string_column(&b, "split", &flows.display)?;
            let ep = string_column(&b, "episode_id", &flows.display)?;
            let step = b
                .column_by_name("step")
                .and_then(|c| c.as_any().downcast_ref::<UInt32Array>())
                .ok_or_else(|| {
                    PolicyDataError::Bad(format!("{}: no u32 column \"step\"", flows.display))
                })?;
            let keys: Vec<(String, String, u32)> = (0..b.num_rows())
                .map(|i| {
                    (
                        split.value(i).to_string(),
                        ep.value(i).to_string(),
                        step.value(i),
                    )
                })
                .collect();
            if !keys.iter().any(|k| found.contains_key(k)) {
                continue;
            }
            let pooled = field_inputs(&b, &flows.display, flows.height, flows.width, pool)?;
            for (i, k) in keys.into_iter().enumerate() {
                if found.contains_key(&k) {
                    fields.insert(k, pooled[i * l.flow_len()..][..l.flow_len()].to_vec());
                }
            }
        }
        for v in actions.values_mut() {
            v.sort_by_key(|(s, _)| *s);
        }
        let mut outputs = Vec::new();
        let mut rows_total = 0u64;
        for role in roles {
            let mut cols = SampleColumns::default();
            for ((split, ep, step), (r, px, state)) in &found {
                if r != role {
                    continue;
                }
                let field = fields
                    .get(&(split.clone(), ep.clone(), *step))
                    .ok_or_else(|| {
                        PolicyDataError::Bad(format!(
                            "{}: no flow for episode {ep} step {step}, which the manifest names",
                            flows.display
                        ))
                    })?;
                let times = match (&self.copies, role) {
                    (Some(c), SampleRole::Retrieved) => c
                        .get(&(frames.dataset.clone(), split.clone(), ep.clone(), *step))
                        .copied()
                        .unwrap_or(0),
                    _ => 1,
                };
                let episode = &actions[&(split.clone(), ep.clone())];
                let at = episode.partition_point(|(s, _)| s < step);
                for _ in 0..times {
                    for j in 0..l.chunk {
                        let (_, a) = &episode[(at + j).min(episode.len() - 1)];
                        cols.actions.extend_from_slice(a);
                    }
                    cols.dataset.push(frames.dataset.clone());
                    cols.split.push(split.clone());
                    cols.episode.push(ep.clone());
                    cols.step.push(*step);
                    cols.pixels.push(px.clone());
                    cols.flow.extend_from_slice(field);
                    cols.state.extend_from_slice(state);
                }
            }
            if cols.step.is_empty() {
                continue;
            }
            let rel = self.part(*role, &frames.dataset, &frames.unit);
            let (rows, bytes) = cols.write(&self.root, &rel, &l, &self.options)?;
            rows_total += rows;
            outputs.push(OutputFile {
                path: rel,
                rows,
                bytes,
            });
        }
        Ok(UnitOutcome {
            outputs,
            rows: rows_total,
            quarantined: vec![],
        })
    }
}

/// Copies of each retrieved frame (key `(dataset, split, episode_id, step)`) from the
/// manifest's weights by systematic resampling: in key order, frame `i` gets
/// `floor(C_i + 1/2) - floor(C_{i-1} + 1/2)` copies, `C_i` the running sum of the weights
/// scaled to total the number of retrieved frames. The copies then total that number, each
/// frame's within one of its share (Kitagawa, 1996), with no random draw to seed.
fn retrieved_copies(
    manifest: &Manifest,
) -> Result<HashMap<(String, String, String, u32), u32>, String> {
    let mut keyed: Vec<((String, String, String, u32), f64)> = Vec::new();
    for (dataset, episodes) in &manifest.rows {
        for ((split, ep), steps) in episodes {
            for &(step, role, w) in steps {
                if role == SampleRole::Retrieved {
                    keyed.push(((dataset.clone(), split.clone(), ep.clone(), step), w));
                }
            }
        }
    }
    keyed.sort_by(|a, b| a.0.cmp(&b.0));
    let weights: Vec<f64> = keyed.iter().map(|(_, w)| *w).collect();
    let copies = systematic_copies(&weights)
        .ok_or("--weighting manifest: the retrieved rows' weights sum to 0".to_string())?;
    Ok(keyed.into_iter().map(|(k, _)| k).zip(copies).collect())
}

/// Systematic resampling of `weights` into as many whole copies as there are weights (see
/// [`retrieved_copies`]); `None` when the weights sum to 0.
fn systematic_copies(weights: &[f64]) -> Option<Vec<u32>> {
    let total: f64 = weights.iter().sum();
    if weights.is_empty() {
        return Some(vec![]);
    }
    if !(total > 0.0 && total.is_finite()) {
        return None;
    }
    let n = weights.len() as f64;
    let mut out = Vec::with_capacity(weights.len());
    let (mut running, mut before) = (0f64, 0f64);
    for &w in weights {
        running += w;
        let at = (running / total * n + 0.5).floor();
        out.push((at - before).max(0.0) as u32);
        before = at;
    }
    Some(out)
}

/// The camera of a frames file with the stored size of its first picture.
fn picture_size(root: &Root, f: &InputFile) -> Result<(String, usize, usize), PolicyDataError> {
    if let Some(b) = f.read(root, Some(vec![0]), &[f.camera.as_str()])?.next() {
        let b = b?;
        let s = b
            .column(0)
            .as_any()
            .downcast_ref::<arrow::array::StructArray>()
            .ok_or_else(|| {
                PolicyDataError::Bad(format!(
                    "{}: {:?} is not an image column",
                    f.display, f.camera
                ))
            })?;
        let dim = |name: &str| {
            s.column_by_name(name)
                .and_then(|c| c.as_any().downcast_ref::<UInt32Array>())
                .filter(|c| !c.is_empty() && c.is_valid(0))
                .map(|c| c.value(0) as usize)
        };
        if let (Some(h), Some(w)) = (dim("height"), dim("width")) {
            return Ok((f.camera.clone(), h, w));
        }
    }
    Err(PolicyDataError::Bad(format!(
        "{}: the first {:?} picture has no stored size",
        f.display, f.camera
    )))
}

#[derive(Default)]
struct SampleColumns {
    dataset: Vec<String>,
    split: Vec<String>,
    episode: Vec<String>,
    step: Vec<u32>,
    pixels: Vec<Vec<u8>>,
    flow: Vec<f32>,
    actions: Vec<f32>,
    state: Vec<f32>,
}

impl SampleColumns {
    fn write(
        &self,
        root: &Root,
        rel: &str,
        l: &SampleLayout,
        options: &SampleOptions,
    ) -> Result<(u64, u64), PolicyDataError> {
        let schema = l.schema(options);
        let err = |e: arrow::error::ArrowError| PolicyDataError::Bad(format!("{rel}: {e}"));
        let list = |v: &[f32], n: usize| -> Result<ArrayRef, PolicyDataError> {
            Ok(Arc::new(
                FixedSizeListArray::try_new(
                    Arc::new(Field::new_list_field(DataType::Float32, true)),
                    n as i32,
                    Arc::new(Float32Array::from(v.to_vec())),
                    None,
                )
                .map_err(err)?,
            ))
        };
        let mut w = TableWriter::create(root, rel, &schema)
            .map_err(|e| PolicyDataError::Bad(e.to_string()))?;
        let n = self.step.len();
        for start in (0..n).step_by(SAMPLE_ROW_GROUP) {
            let end = (start + SAMPLE_ROW_GROUP).min(n);
            let r = start..end;
            let mut cols: Vec<ArrayRef> = vec![
                Arc::new(StringArray::from(self.dataset[r.clone()].to_vec())),
                Arc::new(StringArray::from(self.split[r.clone()].to_vec())),
                Arc::new(StringArray::from(self.episode[r.clone()].to_vec())),
                Arc::new(UInt32Array::from(self.step[r.clone()].to_vec())),
                Arc::new(BinaryArray::from_iter_values(self.pixels[r.clone()].iter())),
                list(
                    &self.flow[start * l.flow_len()..end * l.flow_len()],
                    l.flow_len(),
                )?,
                list(
                    &self.actions[start * l.actions_len()..end * l.actions_len()],
                    l.actions_len(),
                )?,
            ];
            if l.state_dim > 0 {
                cols.push(list(
                    &self.state[start * l.state_dim..end * l.state_dim],
                    l.state_dim,
                )?);
            }
            let batch = RecordBatch::try_new(schema.clone(), cols).map_err(err)?;
            w.write_row_group(&batch)
                .map_err(|e| PolicyDataError::Bad(e.to_string()))?;
        }
        w.commit().map_err(|e| PolicyDataError::Bad(e.to_string()))
    }
}

/// The values of a fixed-size list column of `n` floats without NULLs.
fn floats<'a>(
    b: &'a RecordBatch,
    name: &str,
    n: usize,
    display: &str,
) -> Result<&'a [f32], VaeDataError> {
    crate::input::float_rows(b, name, n).map_err(|m| VaeDataError::Bad(format!("{display}: {m}")))
}

impl Stage for SampleStage {
    type Work<'a> = &'a InputFile;

    fn name(&self) -> &str {
        STAGE
    }

    fn scope(&self) -> String {
        self.id.clone()
    }

    fn units(&self) -> Result<Vec<Unit<&InputFile>>, JobError> {
        let fp = |f: &ObjectInfo| InputFingerprint {
            path: f.rel.clone(),
            size: f.size,
            version: f.version.clone(),
        };
        let mut units: Vec<Unit<&InputFile>> = self
            .frames
            .iter()
            .map(|f| {
                let mut inputs = vec![fp(&f.info), fp(&self.manifest.info)];
                if let Some(fl) = self.flows.get(&(f.dataset.clone(), f.unit.clone())) {
                    inputs.push(fp(&fl.info));
                }
                Unit {
                    work: f,
                    spec: UnitSpec {
                        id: format!("{}/{}/{}", self.id, f.dataset, f.unit),
                        inputs,
                        config_hash: self.id.clone(),
                    },
                }
            })
            .collect();
        units.sort_by(|a, b| a.spec.id.cmp(&b.spec.id));
        Ok(units)
    }

    fn run_unit(&self, f: &&InputFile, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        let out = self.prepare(f).map_err(UnitFailure::failed)?;
        ctx.add_rows(out.rows);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn systematic_copies_total_the_rows_and_follow_the_weights() {
        assert_eq!(systematic_copies(&[1.0, 1.0, 1.0]), Some(vec![1, 1, 1]));
        // Weights 3 : 1 over four rows, the heavy ones first.
        assert_eq!(
            systematic_copies(&[3.0, 3.0, 1.0, 1.0]),
            Some(vec![2, 1, 1, 0])
        );
        let w: Vec<f64> = (0..1000).map(|i| ((i * 7919) % 13) as f64).collect();
        let c = systematic_copies(&w).unwrap();
        assert_eq!(c.iter().sum::<u32>(), 1000);
        let total: f64 = w.iter().sum();
        for (wi, ci) in w.iter().zip(&c) {
            let share = wi / total * 1000.0;
            assert!(
                (f64::from(*ci) - share).abs() < 1.0,
                "{wi}: {ci} vs {share}"
            );
        }
        assert_eq!(systematic_copies(&[0.0, 0.0]), None);
        assert_eq!(systematic_copies(&[]), Some(vec![]));
    }
}
