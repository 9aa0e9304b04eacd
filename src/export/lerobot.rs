//! A retrieval run as a LeRobot v3.0 dataset (`flowret export --format lerobot`), the layout
//! `lerobot` 0.4 reads with `LeRobotDataset(repo_id, root=DIR)`:
//!
//! - `meta/info.json`: `codebase_version` `v3.0`, `fps`, the features (dtype, shape, names),
//!   `data_path` and `video_path` (null: pictures are embedded), `chunks_size`, `splits`.
//! - `meta/tasks.parquet`: one row per task, the task text as the pandas index (LeRobot reads the
//!   file through pandas and looks tasks up by that index).
//! - `meta/episodes/chunk-000/file-000.parquet`: one row per episode (its frames' range in the
//!   data files and where it came from).
//! - `meta/stats.json`: per-feature statistics ([`super::stats`]).
//! - `data/chunk-CCC/file-FFF.parquet`: the frames, episodes whole within a file, a new file
//!   once one passes LeRobot's 100 MB default.
//!
//! Episodes: the manifest's rows of one role in one source episode, each with its window
//! `[step, window_end]`, are merged where the windows overlap or touch; each merged run becomes
//! one LeRobot episode holding every source frame of the run. So a retrieved frame's action
//! chunk is the source's own next actions (LeRobot's `delta_timestamps` read them from the
//! episode's later frames), and no frame is written twice for overlapping windows. Frames inside
//! a run that the manifest does not name themselves (a window's tail) are marked
//! `retrieval.role = "window"` with weight 0. Targets come first, then retrieved episodes; within
//! a role, episodes follow the source frames files (sorted by dataset and unit), so the export
//! streams the frames once in file order.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{
    Array, ArrayRef, AsArray, BinaryArray, FixedSizeListArray, Float32Array, Int64Array, ListArray,
    StringArray, StructArray, UInt32Array,
};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, Fields, Schema, SchemaRef};
use arrow::record_batch::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::file::properties::WriterProperties;
use rayon::prelude::*;
use serde::Serialize;
use serde_json::{json, Value};

use super::stats::{NumericStats, PictureStats};
use super::ExportError;
use crate::input::{field_inputs, float_rows, flow_files, frame_files, state_width, InputFile};
use crate::records::manifest::{self, ManifestRow, Role};
use crate::store::parquet::ParquetInput;
use crate::store::{layout, Root};

/// The format version written into `meta/info.json` (LeRobot's `CODEBASE_VERSION`).
pub const CODEBASE_VERSION: &str = "v3.0";
/// Files per chunk folder (LeRobot's `DEFAULT_CHUNK_SIZE`).
pub const CHUNKS_SIZE: u64 = 1000;
/// A data file is closed at the first episode boundary past this size (LeRobot's
/// `DEFAULT_DATA_FILE_SIZE_IN_MB`).
pub const DATA_FILE_MB: u64 = 100;
/// Recorded in `info.json` as LeRobot does (`DEFAULT_VIDEO_FILE_SIZE_IN_MB`); no video is
/// written.
pub const VIDEO_FILE_MB: u64 = 200;
/// Frames per row group of a data file: a few MB of pictures.
const ROW_GROUP_FRAMES: usize = 1000;
/// The frames footer's mapping record, whose `control_hz` gives the fps where the episodes
/// table has none.
const META_MAPPING: &str = "flowret.mapping";
/// The pandas version named in `tasks.parquet`'s pandas metadata (the layout is pandas 2's).
const PANDAS_VERSION: &str = "2.2.3";

/// What to export and how.
#[derive(Debug, Clone)]
pub struct LeRobotOptions {
    /// The retrieval run whose manifest is exported.
    pub run: String,
    /// The dataset folder to create; it must not exist yet.
    pub out: PathBuf,
    /// The camera exported as `observation.images.<camera>` (default: the target dataset's
    /// primary camera); every exported dataset must have it.
    pub camera: Option<String>,
    /// Adds `observation.flow`: each frame's stored flow field pooled to `side x side x 2`.
    pub flow_side: Option<usize>,
    /// Frames per second (default: the frames' control rate, which must be a whole number).
    pub fps: Option<u32>,
}

/// What an export wrote.
#[derive(Debug, Clone, Serialize)]
pub struct LeRobotReport {
    pub out: String,
    pub run: String,
    pub method: String,
    pub camera: String,
    pub fps: u32,
    pub frames: u64,
    pub episodes: u64,
    pub target_episodes: u64,
    pub retrieved_episodes: u64,
    /// Frames by `retrieval.role`: `target`, `retrieved` and `window`.
    pub frames_by_role: BTreeMap<String, u64>,
    pub tasks: u64,
    pub data_files: u64,
    pub bytes: u64,
    pub state_dim: usize,
    pub action_dim: usize,
    pub flow_side: Option<usize>,
    /// Wall seconds of the whole export (in this report only, never in the dataset).
    pub seconds: f64,
}

/// A run of merged windows of one role in one source episode: one exported episode.
#[derive(Debug, Clone)]
struct Segment {
    role: Role,
    dataset: String,
    split: String,
    episode_id: String,
    /// First and last source step, inclusive.
    from: u32,
    to: u32,
    /// The manifest rows inside, by step: (distance, rank, weight).
    rows: HashMap<u32, (Option<f32>, Option<u64>, f64)>,
}

impl Segment {
    fn best(&self) -> (Option<u64>, Option<f32>) {
        let rank = self.rows.values().filter_map(|r| r.1).min();
        let distance = self
            .rows
            .values()
            .filter_map(|r| r.0)
            .min_by(|a, b| a.total_cmp(b));
        (rank, distance)
    }
}

/// Merges each (role, episode)'s windows into segments, in key order.
fn segments(rows: &[ManifestRow]) -> Vec<Segment> {
    let mut by_episode: BTreeMap<(Role, &str, &str, &str), Vec<&ManifestRow>> = BTreeMap::new();
    for r in rows {
        by_episode
            .entry((r.role, &r.dataset, &r.split, &r.episode_id))
            .or_default()
            .push(r);
    }
    let mut out = Vec::new();
    for ((role, dataset, split, episode_id), mut rows) in by_episode {
        rows.sort_by_key(|r| r.step);
        let mut current: Option<Segment> = None;
        for r in rows {
            let end = r.window_end.max(r.step);
            match &mut current {
                Some(s) if r.step <= s.to.saturating_add(1) => {
                    s.to = s.to.max(end);
                    s.rows.insert(r.step, (r.distance, r.rank, r.weight));
                }
                _ => {
                    if let Some(s) = current.take() {
                        out.push(s);
                    }
                    current = Some(Segment {
                        role,
                        dataset: dataset.to_string(),
                        split: split.to_string(),
                        episode_id: episode_id.to_string(),
                        from: r.step,
                        to: end,
                        rows: HashMap::from([(r.step, (r.distance, r.rank, r.weight))]),
                    });
                }
            }
        }
        out.extend(current);
    }
    out
}

/// One source frame of a segment, as read from its frames file.
struct Frame {
    step: u32,
    picture: Vec<u8>,
    size: (u32, u32),
    state: Vec<f32>,
    action: Vec<f32>,
    language: Option<String>,
}

/// The layout every exported frame shares, fixed by the first files read.
struct Layout {
    camera: String,
    fps: u32,
    /// Height and width of every picture.
    picture: Option<(u32, u32)>,
    state_dim: usize,
    action_dim: usize,
    flow_side: Option<usize>,
}

impl Layout {
    fn feature_key(&self) -> String {
        format!("observation.images.{}", self.camera)
    }

    fn schema(&self) -> SchemaRef {
        let item = |t: DataType| Arc::new(Field::new_list_field(t, true));
        let vector = |n: usize| DataType::FixedSizeList(item(DataType::Float32), n as i32);
        let mut fields = vec![Field::new(
            self.feature_key(),
            DataType::Struct(image_fields()),
            true,
        )];
        if self.state_dim > 0 {
            fields.push(Field::new(
                "observation.state",
                vector(self.state_dim),
                true,
            ));
        }
        fields.push(Field::new("action", vector(self.action_dim), true));
        if self.flow_side.is_some() {
            fields.push(Field::new("observation.flow", nested_list_type(3), true));
        }
        for (name, t) in [
            ("timestamp", DataType::Float32),
            ("frame_index", DataType::Int64),
            ("episode_index", DataType::Int64),
            ("index", DataType::Int64),
            ("task_index", DataType::Int64),
            ("source.dataset", DataType::Utf8),
            ("source.split", DataType::Utf8),
            ("source.episode_id", DataType::Utf8),
            ("source.step", DataType::Int64),
            ("retrieval.role", DataType::Utf8),
            ("retrieval.distance", DataType::Float32),
            ("retrieval.rank", DataType::Int64),
            ("retrieval.weight", DataType::Float32),
        ] {
            fields.push(Field::new(name, t, true));
        }
        Arc::new(Schema::new(fields))
    }

    /// `info.json`'s `features`, in the data files' column order.
    fn features(&self) -> Value {
        let (h, w) = self.picture.unwrap_or((0, 0));
        let mut f = serde_json::Map::new();
        f.insert(
            self.feature_key(),
            json!({"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]}),
        );
        if self.state_dim > 0 {
            f.insert(
                "observation.state".into(),
                json!({"dtype": "float32", "shape": [self.state_dim], "names": names("state", self.state_dim)}),
            );
        }
        f.insert(
            "action".into(),
            json!({"dtype": "float32", "shape": [self.action_dim], "names": names("action", self.action_dim)}),
        );
        if let Some(s) = self.flow_side {
            f.insert(
                "observation.flow".into(),
                json!({"dtype": "float32", "shape": [s, s, 2], "names": ["height", "width", "uv"]}),
            );
        }
        for (name, dtype) in [
            ("timestamp", "float32"),
            ("frame_index", "int64"),
            ("episode_index", "int64"),
            ("index", "int64"),
            ("task_index", "int64"),
            ("source.dataset", "string"),
            ("source.split", "string"),
            ("source.episode_id", "string"),
            ("source.step", "int64"),
            ("retrieval.role", "string"),
            ("retrieval.distance", "float32"),
            ("retrieval.rank", "int64"),
            ("retrieval.weight", "float32"),
        ] {
            f.insert(
                name.into(),
                json!({"dtype": dtype, "shape": [1], "names": null}),
            );
        }
        Value::Object(f)
    }
}

/// `prefix_0` .. `prefix_{n-1}`: LeRobot lists a vector's element names.
fn names(prefix: &str, n: usize) -> Vec<String> {
    (0..n).map(|i| format!("{prefix}_{i}")).collect()
}

/// The Arrow type of Hugging Face `datasets`' `Image` feature: the encoded bytes and a path.
fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// `depth` nested lists of f32: the storage of `datasets`' `Array2D`/`Array3D` features.
fn nested_list_type(depth: usize) -> DataType {
    let mut t = DataType::Float32;
    for _ in 0..depth {
        t = DataType::List(Arc::new(Field::new_list_field(t, true)));
    }
    t
}

/// The statistics of every numeric feature, gathered as the frames are written.
struct Stats {
    picture: PictureStats,
    state: NumericStats,
    action: NumericStats,
    flow: Option<NumericStats>,
    /// timestamp, frame_index, episode_index, index, task_index.
    scalars: Vec<(&'static str, NumericStats)>,
}

impl Stats {
    fn new(layout: &Layout) -> Self {
        Stats {
            picture: PictureStats::default(),
            state: NumericStats::new(layout.state_dim),
            action: NumericStats::new(layout.action_dim),
            flow: layout.flow_side.map(|s| NumericStats::new(s * s * 2)),
            scalars: [
                "timestamp",
                "frame_index",
                "episode_index",
                "index",
                "task_index",
            ]
            .into_iter()
            .map(|n| (n, NumericStats::new(1)))
            .collect(),
        }
    }

    fn to_json(&self, layout: &Layout) -> Value {
        let mut out = serde_json::Map::new();
        out.insert(layout.feature_key(), self.picture.to_json());
        if layout.state_dim > 0 {
            out.insert(
                "observation.state".into(),
                self.state.to_json(&[layout.state_dim]),
            );
        }
        out.insert("action".into(), self.action.to_json(&[layout.action_dim]));
        if let (Some(f), Some(s)) = (&self.flow, layout.flow_side) {
            out.insert("observation.flow".into(), f.to_json(&[s, s, 2]));
        }
        for (name, s) in &self.scalars {
            out.insert((*name).into(), s.to_json(&[1]));
        }
        Value::Object(out)
    }
}

/// The data files, rolled at episode boundaries.
struct DataFiles {
    dir: PathBuf,
    schema: SchemaRef,
    chunk: u64,
    file: u64,
    writer: Option<(PathBuf, ArrowWriter<File>)>,
    files: u64,
    bytes: u64,
}

impl DataFiles {
    /// Where the next episode goes: the open file, or a new one once the open one is full.
    fn episode_file(&mut self) -> Result<(u64, u64), ExportError> {
        let full = self.writer.as_ref().is_some_and(|(_, w)| {
            w.bytes_written() as u64 + w.in_progress_size() as u64 >= DATA_FILE_MB * 1024 * 1024
        });
        if full {
            self.close()?;
            if self.file + 1 == CHUNKS_SIZE {
                self.chunk += 1;
                self.file = 0;
            } else {
                self.file += 1;
            }
        }
        if self.writer.is_none() {
            let path = self.dir.join(chunk_file("data", self.chunk, self.file));
            let file = create_file(&path)?;
            let props = WriterProperties::builder()
                .set_compression(crate::store::parquet::zstd(3))
                .set_max_row_group_row_count(Some(ROW_GROUP_FRAMES))
                .build();
            let w = ArrowWriter::try_new(file, self.schema.clone(), Some(props))
                .map_err(|e| parquet_error(&path, e))?;
            self.writer = Some((path, w));
            self.files += 1;
        }
        Ok((self.chunk, self.file))
    }

    fn write(&mut self, batch: &RecordBatch) -> Result<(), ExportError> {
        if let Some((path, w)) = &mut self.writer {
            w.write(batch).map_err(|e| parquet_error(path, e))?;
        }
        Ok(())
    }

    fn close(&mut self) -> Result<(), ExportError> {
        if let Some((path, w)) = self.writer.take() {
            w.close().map_err(|e| parquet_error(&path, e))?;
            self.bytes += std::fs::metadata(&path)
                .map_err(|e| io_error(&path, e))?
                .len();
        }
        Ok(())
    }
}

/// `<top>/chunk-CCC/file-FFF.parquet`, LeRobot's `CHUNK_FILE_PATTERN`.
fn chunk_file(top: &str, chunk: u64, file: u64) -> String {
    format!("{top}/chunk-{chunk:03}/file-{file:03}.parquet")
}

fn io_error(path: &Path, source: std::io::Error) -> ExportError {
    ExportError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn parquet_error(path: &Path, source: parquet::errors::ParquetError) -> ExportError {
    ExportError::Parquet {
        path: path.display().to_string(),
        source,
    }
}

fn create_file(path: &Path) -> Result<File, ExportError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| io_error(parent, e))?;
    }
    File::create(path).map_err(|e| io_error(path, e))
}

/// One exported episode's row of `meta/episodes`.
struct EpisodeRecord {
    task: String,
    length: u64,
    chunk: u64,
    file: u64,
    from_index: u64,
    segment: Segment,
}

/// The export: every segment's frames through the data files, then the metadata.
struct Writer {
    layout: Layout,
    data: DataFiles,
    stats: Stats,
    tasks: Vec<String>,
    task_index: HashMap<String, u64>,
    episodes: Vec<EpisodeRecord>,
    frames: u64,
    frames_by_role: BTreeMap<String, u64>,
}

/// Exports the manifest of `opts.run` in `root` as a LeRobot v3.0 dataset at `opts.out`. The
/// dataset is written into a hidden sibling folder and renamed into place when complete, so
/// `opts.out` appears whole or not at all; an existing `opts.out` is refused.
pub fn export(root: &Root, opts: &LeRobotOptions) -> Result<LeRobotReport, ExportError> {
    let started = Instant::now();
    if opts.out.exists() {
        return Err(ExportError::Exists(opts.out.display().to_string()));
    }
    if let Some(s) = opts.flow_side {
        if s == 0 {
            return Err(ExportError::Bad("--flow-side must be at least 1".into()));
        }
    }
    let name = opts
        .out
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .ok_or_else(|| {
            ExportError::Bad(format!(
                "{}: not a folder name to create",
                opts.out.display()
            ))
        })?;
    remove_dead_partials(&opts.out, &name);
    let partial =
        opts.out
            .with_file_name(format!("{}{}", partial_prefix(&name), std::process::id()));
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| io_error(&partial, e))?;
    }
    std::fs::create_dir_all(&partial).map_err(|e| io_error(&partial, e))?;
    let result = export_into(root, opts, &partial);
    match result {
        Ok(mut report) => {
            std::fs::rename(&partial, &opts.out).map_err(|e| io_error(&opts.out, e))?;
            report.seconds = started.elapsed().as_secs_f64();
            Ok(report)
        }
        Err(e) => {
            // Best effort: the error that stopped the export is the one to report.
            let _ = std::fs::remove_dir_all(&partial);
            Err(e)
        }
    }
}

/// The hidden sibling an export of `name` is written into, less the writer's process id.
fn partial_prefix(name: &str) -> String {
    format!(".{name}.partial-")
}

/// Removes partial exports of `out` left by processes of this host that no longer run (a
/// killed export's folder), as the root removes a killed worker's staged files; best effort.
fn remove_dead_partials(out: &Path, name: &str) {
    let Some(parent) = out.parent().map(|p| {
        if p.as_os_str().is_empty() {
            Path::new(".")
        } else {
            p
        }
    }) else {
        return;
    };
    let prefix = partial_prefix(name);
    for e in std::fs::read_dir(parent).into_iter().flatten().flatten() {
        let file_name = e.file_name().to_string_lossy().to_string();
        let Some(pid) = file_name
            .strip_prefix(&prefix)
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

fn export_into(
    root: &Root,
    opts: &LeRobotOptions,
    dir: &Path,
) -> Result<LeRobotReport, ExportError> {
    let file = manifest::read(root, &opts.run)?;
    if file.rows.is_empty() {
        return Err(ExportError::Bad(format!(
            "{}: the manifest has no rows to export",
            file.display
        )));
    }
    let segments = segments(&file.rows);
    let datasets_of = |role: Role| -> Vec<String> {
        segments
            .iter()
            .filter(|s| s.role == role)
            .map(|s| s.dataset.clone())
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect()
    };
    let (targets, priors) = (datasets_of(Role::Target), datasets_of(Role::Retrieved));
    let all: Vec<String> = targets
        .iter()
        .chain(&priors)
        .cloned()
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let first = targets.first().unwrap_or(&all[0]).clone();
    let camera = match &opts.camera {
        Some(c) => c.clone(),
        None => frame_files(root, std::slice::from_ref(&first), None)?
            .files
            .first()
            .map(|f| f.camera.clone())
            .ok_or_else(|| ExportError::Bad(format!("dataset {first:?} has no frames files")))?,
    };
    let inputs = frame_files(root, &all, Some(&camera))?;
    let state_dim = state_width(root, &inputs.files)?;
    let fps = match opts.fps {
        Some(f) if f > 0 => f,
        Some(_) => return Err(ExportError::Bad("--fps must be at least 1".into())),
        None => control_rate(root, &inputs.files)?,
    };
    let flows: HashMap<(String, String), InputFile> = match opts.flow_side {
        Some(_) => flow_files(root, &all)?
            .into_iter()
            .map(|f| ((f.dataset.clone(), f.unit.clone()), f))
            .collect(),
        None => HashMap::new(),
    };
    let layout = Layout {
        camera,
        fps,
        picture: None,
        state_dim,
        action_dim: inputs.action_dim,
        flow_side: opts.flow_side,
    };
    let mut w = Writer {
        stats: Stats::new(&layout),
        data: DataFiles {
            dir: dir.to_path_buf(),
            schema: layout.schema(),
            chunk: 0,
            file: 0,
            writer: None,
            files: 0,
            bytes: 0,
        },
        layout,
        tasks: Vec::new(),
        task_index: HashMap::new(),
        episodes: Vec::new(),
        frames: 0,
        frames_by_role: BTreeMap::new(),
    };
    for role in [Role::Target, Role::Retrieved] {
        // (dataset, split, episode) -> this role's segments there.
        let mut wanted: HashMap<(&str, &str, &str), Vec<&Segment>> = HashMap::new();
        for s in segments.iter().filter(|s| s.role == role) {
            wanted
                .entry((&s.dataset, &s.split, &s.episode_id))
                .or_default()
                .push(s);
        }
        let mut found = 0usize;
        for f in inputs
            .files
            .iter()
            .filter(|f| wanted.keys().any(|(d, _, _)| *d == f.dataset.as_str()))
        {
            let read = read_file(root, f, &w.layout, &wanted)?;
            if read.is_empty() {
                continue;
            }
            let mut fields = match w.layout.flow_side {
                Some(side) => {
                    let flow_file = flows
                        .get(&(f.dataset.clone(), f.unit.clone()))
                        .ok_or_else(|| {
                            ExportError::Bad(format!(
                                "{}: no flows file of unit {:?} (run `flowret flow`, or export without --flow)",
                                f.display, f.unit
                            ))
                        })?;
                    Some(read_flows(root, flow_file, &read, side)?)
                }
                None => None,
            };
            for (segment, frames) in read {
                found += 1;
                let segment_fields = fields.as_mut().map(|all| {
                    frames
                        .iter()
                        .filter_map(|x| {
                            let key = (segment.split.clone(), segment.episode_id.clone(), x.step);
                            all.get(&key).map(|v| (x.step, v.clone()))
                        })
                        .collect::<HashMap<u32, Vec<f32>>>()
                });
                w.episode(&segment, frames, segment_fields, &f.display)?;
            }
        }
        let expected = segments.iter().filter(|s| s.role == role).count();
        if found != expected {
            return Err(ExportError::Bad(format!(
                "{}: {} of the manifest's {} {} episode runs were found in the frames files",
                file.display,
                found,
                expected,
                role.name()
            )));
        }
    }
    w.data.close()?;
    w.finish(dir, &file.run, &file.method)
}

/// Reads one frames file's rows that fall in a wanted segment; returns the segments found whole,
/// in the order their first frame comes in the file, each with its frames in step order.
fn read_file(
    root: &Root,
    f: &InputFile,
    layout: &Layout,
    wanted: &HashMap<(&str, &str, &str), Vec<&Segment>>,
) -> Result<Vec<(Segment, Vec<Frame>)>, ExportError> {
    let bad = |m: String| ExportError::Bad(format!("{}: {m}", f.display));
    let mut columns = vec![
        "split",
        "episode_id",
        "step",
        "language",
        "action",
        layout.camera.as_str(),
    ];
    if layout.state_dim > 0 {
        columns.push("state");
    }
    let mut order: Vec<(Segment, Vec<Frame>)> = Vec::new();
    let mut at: HashMap<(String, String, u32), usize> = HashMap::new();
    let mut row = 0usize;
    for b in f.read(root, None, &columns)? {
        let b = b?;
        let (split, episode, step) = frame_keys(&b).map_err(&bad)?;
        let language = arrow::compute::cast(b.column(3), &DataType::Utf8)
            .map_err(|e| bad(format!("language: {e}")))?;
        let language = language.as_string::<i32>();
        let action = float_rows(&b, "action", layout.action_dim)
            .map_err(&bad)?
            .to_vec();
        let state = match layout.state_dim {
            0 => None,
            n => Some(float_rows(&b, "state", n).map_err(&bad)?.to_vec()),
        };
        let picture = b
            .column_by_name(&layout.camera)
            .and_then(|c| c.as_any().downcast_ref::<StructArray>())
            .ok_or_else(|| bad(format!("{:?} is not an image column", layout.camera)))?;
        let bytes = picture
            .column_by_name("bytes")
            .and_then(|c| c.as_any().downcast_ref::<BinaryArray>())
            .ok_or_else(|| bad(format!("{:?} has no bytes", layout.camera)))?;
        let dim = |name: &str| {
            picture
                .column_by_name(name)
                .and_then(|c| c.as_any().downcast_ref::<UInt32Array>())
                .cloned()
        };
        let (height, width) = (dim("height"), dim("width"));
        for i in 0..b.num_rows() {
            let key = (split.value(i), episode.value(i), f.dataset.as_str());
            let Some(segs) = wanted.get(&(key.2, key.0, key.1)) else {
                row += 1;
                continue;
            };
            let s = step.value(i);
            for seg in segs.iter().filter(|g| g.from <= s && s <= g.to) {
                let id = (seg.split.clone(), seg.episode_id.clone(), seg.from);
                let idx = *at.entry(id).or_insert_with(|| {
                    order.push(((*seg).clone(), Vec::new()));
                    order.len() - 1
                });
                if bytes.is_null(i) {
                    return Err(bad(format!("row {row}: the picture is NULL")));
                }
                let size = match (&height, &width) {
                    (Some(h), Some(w)) if h.is_valid(i) && w.is_valid(i) => {
                        (h.value(i), w.value(i))
                    }
                    _ => {
                        let img = image::load_from_memory(bytes.value(i))
                            .map_err(|e| bad(format!("row {row}: picture: {e}")))?;
                        (img.height(), img.width())
                    }
                };
                order[idx].1.push(Frame {
                    step: s,
                    picture: bytes.value(i).to_vec(),
                    size,
                    state: state
                        .as_ref()
                        .map(|v| v[i * layout.state_dim..(i + 1) * layout.state_dim].to_vec())
                        .unwrap_or_default(),
                    action: action[i * layout.action_dim..(i + 1) * layout.action_dim].to_vec(),
                    language: language.is_valid(i).then(|| language.value(i).to_string()),
                });
            }
            row += 1;
        }
    }
    for (seg, frames) in &mut order {
        frames.sort_by_key(|x| x.step);
        let want = (seg.to - seg.from + 1) as usize;
        let contiguous = frames
            .iter()
            .enumerate()
            .all(|(i, x)| x.step == seg.from + i as u32);
        if frames.len() != want || !contiguous {
            return Err(bad(format!(
                "episode {:?} holds {} of the {want} frames (steps {}..={}) the manifest's windows need",
                seg.episode_id,
                frames.len(),
                seg.from,
                seg.to
            )));
        }
    }
    Ok(order)
}

/// The frame key columns a read put first: `split`, `episode_id` (text) and `step` (u32).
fn frame_keys(b: &RecordBatch) -> Result<(&StringArray, &StringArray, &UInt32Array), String> {
    let text = |i: usize, name: &str| {
        b.column(i)
            .as_string_opt::<i32>()
            .ok_or_else(|| format!("column {name:?} is {}, not text", b.column(i).data_type()))
    };
    let step = b
        .column(2)
        .as_any()
        .downcast_ref::<UInt32Array>()
        .ok_or_else(|| format!("column \"step\" is {}, not u32", b.column(2).data_type()))?;
    Ok((text(0, "split")?, text(1, "episode_id")?, step))
}

/// A vector column's values, row-major, checked to be `n` f32 a row.
/// The flow fields of the segments' frames, pooled to `side x side x 2`, by frame key; read
/// in one pass over the flows file.
fn read_flows(
    root: &Root,
    f: &InputFile,
    segments: &[(Segment, Vec<Frame>)],
    side: usize,
) -> Result<HashMap<(String, String, u32), Vec<f32>>, ExportError> {
    let bad = |m: String| ExportError::Bad(format!("{}: {m}", f.display));
    if f.height % side != 0 || f.width % side != 0 || f.height / side != f.width / side {
        return Err(bad(format!(
            "the stored {}x{} fields do not pool evenly to {side}x{side} (--flow-side)",
            f.width, f.height
        )));
    }
    let pool = f.height / side;
    let len = side * side * 2;
    let mut spans: HashMap<(&str, &str), Vec<(u32, u32)>> = HashMap::new();
    for (s, _) in segments {
        spans
            .entry((s.split.as_str(), s.episode_id.as_str()))
            .or_default()
            .push((s.from, s.to));
    }
    let mut out = HashMap::new();
    for b in f.read(root, None, &["split", "episode_id", "step", "flow"])? {
        let b = b?;
        let (split, episode, step) = frame_keys(&b).map_err(&bad)?;
        let keep: Vec<bool> = (0..b.num_rows())
            .map(|i| {
                spans
                    .get(&(split.value(i), episode.value(i)))
                    .is_some_and(|v| v.iter().any(|(a, z)| (*a..=*z).contains(&step.value(i))))
            })
            .collect();
        if !keep.iter().any(|k| *k) {
            continue;
        }
        let kept = arrow::compute::filter_record_batch(&b, &keep.into())
            .map_err(|e| bad(e.to_string()))?;
        let pooled = field_inputs(&kept, &f.display, f.height, f.width, pool)?;
        let (split, episode, steps) = frame_keys(&kept).map_err(&bad)?;
        for i in 0..kept.num_rows() {
            out.insert(
                (
                    split.value(i).to_string(),
                    episode.value(i).to_string(),
                    steps.value(i),
                ),
                pooled[i * len..(i + 1) * len].to_vec(),
            );
        }
    }
    for (seg, frames) in segments {
        for x in frames {
            if !out.contains_key(&(seg.split.clone(), seg.episode_id.clone(), x.step)) {
                return Err(bad(format!(
                    "no flow for episode {:?} step {}, which the export's window holds",
                    seg.episode_id, x.step
                )));
            }
        }
    }
    Ok(out)
}

/// The frames' control rate, one whole number for all files: the episodes table's `control_hz`
/// of each frames file's unit (every source fills it where the rate is documented), else the
/// frames footer's mapping record.
fn control_rate(root: &Root, files: &[InputFile]) -> Result<u32, ExportError> {
    let mut rate: Option<(f64, String)> = None;
    for f in files {
        let episodes = layout::table_part(layout::EPISODES, &f.dataset, &f.unit);
        let display = format!("{}/{episodes}", root.display().trim_end_matches('/'));
        let from_episodes = match ParquetInput::reader(root, &episodes, &display) {
            Ok(b) => {
                let mut hz = None;
                let has = b.schema().field_with_name("control_hz").is_ok();
                if has {
                    let i = b.schema().index_of("control_hz").unwrap_or(0);
                    let mask = parquet::arrow::ProjectionMask::roots(b.parquet_schema(), [i]);
                    let reader = b
                        .with_projection(mask)
                        .build()
                        .map_err(|e| ExportError::Bad(format!("{display}: {e}")))?;
                    for batch in reader {
                        let batch =
                            batch.map_err(|e| ExportError::Bad(format!("{display}: {e}")))?;
                        let c = arrow::compute::cast(batch.column(0), &DataType::Float64)
                            .map_err(|e| ExportError::Bad(format!("{display}: {e}")))?;
                        let c = c.as_primitive::<arrow::datatypes::Float64Type>();
                        if let Some(v) = c.iter().flatten().next() {
                            hz = Some(v);
                            break;
                        }
                    }
                }
                hz
            }
            Err(_) => None,
        };
        let hz = match from_episodes {
            Some(hz) => Some(hz),
            None => f
                .reader(root)?
                .schema()
                .metadata()
                .get(META_MAPPING)
                .and_then(|v| serde_json::from_str::<Value>(v).ok())
                .and_then(|v| v.get("control_hz").and_then(Value::as_f64)),
        };
        let Some(hz) = hz else {
            return Err(ExportError::Bad(format!(
                "{}: no control rate (neither its episodes' control_hz nor its footer's {META_MAPPING}); give --fps",
                f.display
            )));
        };
        match &rate {
            Some((r, first)) if *r != hz => {
                return Err(ExportError::Bad(format!(
                    "{}: control rate {hz} Hz, but {first} has {r} Hz; a LeRobot dataset has one fps (give --fps)",
                    f.display
                )))
            }
            Some(_) => {}
            None => rate = Some((hz, f.display.clone())),
        }
    }
    let (hz, display) = rate.ok_or_else(|| ExportError::Bad("no frames files".into()))?;
    if hz.fract() != 0.0 || hz < 1.0 || hz > u32::MAX as f64 {
        return Err(ExportError::Bad(format!(
            "{display}: control rate {hz} Hz is not a whole number of frames per second, which LeRobot's fps is; give --fps"
        )));
    }
    Ok(hz as u32)
}

impl Writer {
    /// Writes one segment as the next episode.
    fn episode(
        &mut self,
        seg: &Segment,
        frames: Vec<Frame>,
        flows: Option<HashMap<u32, Vec<f32>>>,
        display: &str,
    ) -> Result<(), ExportError> {
        let bad = |m: String| ExportError::Bad(format!("{display}: {m}"));
        let size = frames[0].size;
        match self.layout.picture {
            None => {
                self.layout.picture = Some(size);
            }
            Some(p) if p != size => {
                return Err(bad(format!(
                    "episode {:?} step {}: a {}x{} picture, but the export's pictures are {}x{} (LeRobot gives a camera one shape)",
                    seg.episode_id, frames[0].step, size.1, size.0, p.1, p.0
                )))
            }
            Some(_) => {}
        }
        if let Some(x) = frames.iter().find(|x| x.size != size) {
            return Err(bad(format!(
                "episode {:?} step {}: a {}x{} picture among {}x{} ones",
                seg.episode_id, x.step, x.size.1, x.size.0, size.1, size.0
            )));
        }
        let task = frames
            .iter()
            .find_map(|x| x.language.clone().filter(|l| !l.is_empty()))
            .unwrap_or_else(|| seg.dataset.clone());
        let task_index = match self.task_index.get(&task) {
            Some(i) => *i,
            None => {
                let i = self.tasks.len() as u64;
                self.tasks.push(task.clone());
                self.task_index.insert(task.clone(), i);
                i
            }
        };
        let (chunk, file) = self.data.episode_file()?;
        let episode_index = self.episodes.len() as i64;
        let n = frames.len();
        let from_index = self.frames;
        // Pictures decode in parallel for their statistics; the bytes are written as stored.
        let pictures = frames
            .par_iter()
            .map(|x| -> Result<PictureStats, ExportError> {
                let rgb = image::load_from_memory(&x.picture)
                    .map_err(|e| {
                        bad(format!(
                            "episode {:?} step {}: picture: {e}",
                            seg.episode_id, x.step
                        ))
                    })?
                    .to_rgb8();
                let mut s = PictureStats::default();
                s.push(rgb.as_raw());
                Ok(s)
            })
            .collect::<Result<Vec<_>, _>>()?;
        for p in &pictures {
            self.stats.picture.merge(p);
        }
        let role_of = |step: u32| -> (&'static str, f32, i64, f32) {
            match seg.rows.get(&step) {
                Some((distance, rank, weight)) => (
                    seg.role.name(),
                    distance.unwrap_or(f32::NAN),
                    rank.map_or(0, |r| r as i64),
                    *weight as f32,
                ),
                None => ("window", f32::NAN, 0, 0.0),
            }
        };
        let fps = self.layout.fps as f32;
        let mut columns: Vec<ArrayRef> = Vec::new();
        let image = StructArray::new(
            image_fields(),
            vec![
                Arc::new(BinaryArray::from_iter_values(
                    frames.iter().map(|x| x.picture.as_slice()),
                )) as ArrayRef,
                Arc::new(StringArray::new_null(n)),
            ],
            None,
        );
        columns.push(Arc::new(image));
        let vector = |values: Vec<f32>, dim: usize| -> ArrayRef {
            Arc::new(FixedSizeListArray::new(
                Arc::new(Field::new_list_field(DataType::Float32, true)),
                dim as i32,
                Arc::new(Float32Array::from(values)),
                None,
            ))
        };
        if self.layout.state_dim > 0 {
            for x in &frames {
                self.stats.state.push(&widen(&x.state));
            }
            columns.push(vector(
                frames
                    .iter()
                    .flat_map(|x| x.state.iter().copied())
                    .collect(),
                self.layout.state_dim,
            ));
        }
        for x in &frames {
            self.stats.action.push(&widen(&x.action));
        }
        columns.push(vector(
            frames
                .iter()
                .flat_map(|x| x.action.iter().copied())
                .collect(),
            self.layout.action_dim,
        ));
        if let (Some(side), Some(flows)) = (self.layout.flow_side, &flows) {
            let mut values = Vec::with_capacity(n * side * side * 2);
            for x in &frames {
                let field = &flows[&x.step];
                if let Some(s) = &mut self.stats.flow {
                    s.push(&widen(field));
                }
                values.extend_from_slice(field);
            }
            columns.push(nested_lists(values, &[n, side, side, 2]));
        }
        let frame_index: Vec<i64> = (0..n as i64).collect();
        let timestamp: Vec<f32> = frame_index.iter().map(|i| *i as f32 / fps).collect();
        let index: Vec<i64> = (0..n as i64).map(|i| from_index as i64 + i).collect();
        for i in 0..n {
            let scalars = [
                timestamp[i] as f64,
                frame_index[i] as f64,
                episode_index as f64,
                index[i] as f64,
                task_index as f64,
            ];
            for (s, v) in self.stats.scalars.iter_mut().zip(scalars) {
                s.1.push(&[v]);
            }
        }
        let roles: Vec<(&str, f32, i64, f32)> = frames.iter().map(|x| role_of(x.step)).collect();
        for r in &roles {
            *self.frames_by_role.entry(r.0.to_string()).or_insert(0) += 1;
        }
        columns.push(Arc::new(Float32Array::from(timestamp)));
        columns.push(Arc::new(Int64Array::from(frame_index)));
        columns.push(Arc::new(Int64Array::from(vec![episode_index; n])));
        columns.push(Arc::new(Int64Array::from(index)));
        columns.push(Arc::new(Int64Array::from(vec![task_index as i64; n])));
        columns.push(Arc::new(StringArray::from(vec![seg.dataset.as_str(); n])));
        columns.push(Arc::new(StringArray::from(vec![seg.split.as_str(); n])));
        columns.push(Arc::new(StringArray::from(vec![
            seg.episode_id.as_str();
            n
        ])));
        columns.push(Arc::new(Int64Array::from_iter_values(
            frames.iter().map(|x| x.step as i64),
        )));
        columns.push(Arc::new(StringArray::from_iter_values(
            roles.iter().map(|r| r.0),
        )));
        columns.push(Arc::new(Float32Array::from_iter_values(
            roles.iter().map(|r| r.1),
        )));
        columns.push(Arc::new(Int64Array::from_iter_values(
            roles.iter().map(|r| r.2),
        )));
        columns.push(Arc::new(Float32Array::from_iter_values(
            roles.iter().map(|r| r.3),
        )));
        let batch = RecordBatch::try_new(self.data.schema.clone(), columns)
            .map_err(|e| bad(format!("episode {:?}: {e}", seg.episode_id)))?;
        self.data.write(&batch)?;
        self.frames += n as u64;
        self.episodes.push(EpisodeRecord {
            task,
            length: n as u64,
            chunk,
            file,
            from_index,
            segment: seg.clone(),
        });
        Ok(())
    }

    /// Writes `meta/`: info, tasks, episodes and stats.
    fn finish(self, dir: &Path, run: &str, method: &str) -> Result<LeRobotReport, ExportError> {
        let total_episodes = self.episodes.len() as u64;
        let info = json!({
            "codebase_version": CODEBASE_VERSION,
            "robot_type": null,
            "total_episodes": total_episodes,
            "total_frames": self.frames,
            "total_tasks": self.tasks.len(),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": VIDEO_FILE_MB,
            "fps": self.layout.fps,
            "splits": {"train": format!("0:{total_episodes}")},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": null,
            "features": self.layout.features(),
            "flowret": {"run": run, "method": method},
        });
        write_json(&dir.join("meta/info.json"), &info)?;
        write_json(
            &dir.join("meta/stats.json"),
            &self.stats.to_json(&self.layout),
        )?;
        write_tasks(&dir.join("meta/tasks.parquet"), &self.tasks)?;
        write_episodes(&dir.join(chunk_file("meta/episodes", 0, 0)), &self.episodes)?;
        let count = |role: Role| {
            self.episodes
                .iter()
                .filter(|e| e.segment.role == role)
                .count() as u64
        };
        Ok(LeRobotReport {
            out: String::new(),
            run: run.to_string(),
            method: method.to_string(),
            camera: self.layout.camera.clone(),
            fps: self.layout.fps,
            frames: self.frames,
            episodes: total_episodes,
            target_episodes: count(Role::Target),
            retrieved_episodes: count(Role::Retrieved),
            frames_by_role: self.frames_by_role,
            tasks: self.tasks.len() as u64,
            data_files: self.data.files,
            bytes: self.data.bytes,
            state_dim: self.layout.state_dim,
            action_dim: self.layout.action_dim,
            flow_side: self.layout.flow_side,
            seconds: 0.0,
        })
    }
}

/// f32 values as the f64 the statistics sum in.
fn widen(values: &[f32]) -> Vec<f64> {
    values.iter().map(|v| *v as f64).collect()
}

/// Row-major `values` as nested lists of `shape` (`shape[0]` rows).
fn nested_lists(values: Vec<f32>, shape: &[usize]) -> ArrayRef {
    let mut array: ArrayRef = Arc::new(Float32Array::from(values));
    let mut count: usize = shape.iter().product();
    for depth in 1..shape.len() {
        let len = shape[shape.len() - depth];
        count /= len;
        let field = Arc::new(Field::new_list_field(array.data_type().clone(), true));
        array = Arc::new(ListArray::new(
            field,
            OffsetBuffer::from_lengths(std::iter::repeat_n(len, count)),
            array,
            None,
        ));
    }
    array
}

fn write_json(path: &Path, value: &Value) -> Result<(), ExportError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| ExportError::Io {
        path: path.display().to_string(),
        source: std::io::Error::other(e),
    })?;
    let mut f = create_file(path)?;
    std::io::Write::write_all(&mut f, text.as_bytes()).map_err(|e| io_error(path, e))
}

fn write_parquet(path: &Path, batch: RecordBatch) -> Result<(), ExportError> {
    let file = create_file(path)?;
    let mut w =
        ArrowWriter::try_new(file, batch.schema(), None).map_err(|e| parquet_error(path, e))?;
    w.write(&batch).map_err(|e| parquet_error(path, e))?;
    w.close().map_err(|e| parquet_error(path, e))?;
    Ok(())
}

/// `meta/tasks.parquet` as pandas writes a frame indexed by the task text: a `task_index`
/// column, the index column `task`, and the pandas metadata naming `task` the index (without
/// it, pandas reads a plain column and LeRobot's lookups by task fail).
fn write_tasks(path: &Path, tasks: &[String]) -> Result<(), ExportError> {
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null},
        ],
        "creator": {"library": "flowret", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": PANDAS_VERSION,
    });
    let schema = Schema::new(vec![
        Field::new("task_index", DataType::Int64, true),
        Field::new("task", DataType::Utf8, true),
    ])
    .with_metadata(HashMap::from([("pandas".to_string(), pandas.to_string())]));
    let batch = RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)),
            Arc::new(StringArray::from_iter_values(tasks)),
        ],
    )
    .map_err(|e| ExportError::Bad(format!("{}: {e}", path.display())))?;
    write_parquet(path, batch)
}

/// `meta/episodes/chunk-000/file-000.parquet`: LeRobot's columns (`episode_index`, `tasks`,
/// `length`, the data file's chunk and file, `dataset_from_index`/`dataset_to_index`, the
/// metadata file's chunk and file) and where each episode came from (`flowret/...`).
fn write_episodes(path: &Path, episodes: &[EpisodeRecord]) -> Result<(), ExportError> {
    let int = |f: &dyn Fn(usize, &EpisodeRecord) -> i64| -> ArrayRef {
        Arc::new(Int64Array::from_iter_values(
            episodes.iter().enumerate().map(|(i, e)| f(i, e)),
        ))
    };
    let text = |f: &dyn Fn(&EpisodeRecord) -> &str| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(episodes.iter().map(f)))
    };
    let tasks = ListArray::new(
        Arc::new(Field::new_list_field(DataType::Utf8, true)),
        OffsetBuffer::from_lengths(std::iter::repeat_n(1, episodes.len())),
        Arc::new(StringArray::from_iter_values(
            episodes.iter().map(|e| e.task.as_str()),
        )),
        None,
    );
    let best: Vec<(Option<u64>, Option<f32>)> = episodes.iter().map(|e| e.segment.best()).collect();
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("episode_index", int(&|i, _| i as i64)),
        ("tasks", Arc::new(tasks)),
        ("length", int(&|_, e| e.length as i64)),
        ("data/chunk_index", int(&|_, e| e.chunk as i64)),
        ("data/file_index", int(&|_, e| e.file as i64)),
        ("dataset_from_index", int(&|_, e| e.from_index as i64)),
        (
            "dataset_to_index",
            int(&|_, e| (e.from_index + e.length) as i64),
        ),
        ("meta/episodes/chunk_index", int(&|_, _| 0)),
        ("meta/episodes/file_index", int(&|_, _| 0)),
        ("flowret/role", text(&|e| e.segment.role.name())),
        ("flowret/dataset", text(&|e| &e.segment.dataset)),
        ("flowret/split", text(&|e| &e.segment.split)),
        ("flowret/episode_id", text(&|e| &e.segment.episode_id)),
        ("flowret/from_step", int(&|_, e| e.segment.from as i64)),
        ("flowret/to_step", int(&|_, e| e.segment.to as i64)),
        (
            "flowret/best_rank",
            Arc::new(Int64Array::from_iter(
                best.iter().map(|b| b.0.map(|r| r as i64)),
            )),
        ),
        (
            "flowret/best_distance",
            Arc::new(Float32Array::from_iter(best.iter().map(|b| b.1))),
        ),
    ];
    let schema = Schema::new(
        columns
            .iter()
            .map(|(n, a)| Field::new(*n, a.data_type().clone(), true))
            .collect::<Vec<_>>(),
    );
    let batch = RecordBatch::try_new(
        Arc::new(schema),
        columns.into_iter().map(|(_, a)| a).collect(),
    )
    .map_err(|e| ExportError::Bad(format!("{}: {e}", path.display())))?;
    write_parquet(path, batch)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(role: Role, ep: &str, step: u32, k: u32, rank: Option<u64>) -> ManifestRow {
        ManifestRow {
            role,
            dataset: "d".into(),
            split: "train".into(),
            episode_id: ep.into(),
            step,
            window_end: step + k,
            distance: rank.map(|r| r as f32),
            rank,
            weight: 1.0,
        }
    }

    #[test]
    fn windows_that_overlap_or_touch_merge_into_one_episode() {
        let rows = vec![
            row(Role::Retrieved, "a", 10, 2, Some(3)),
            row(Role::Retrieved, "a", 3, 2, Some(1)),
            row(Role::Retrieved, "a", 6, 2, Some(2)),
            row(Role::Retrieved, "a", 4, 2, Some(5)),
            row(Role::Retrieved, "b", 0, 2, Some(4)),
            row(Role::Target, "a", 0, 2, None),
        ];
        let s = segments(&rows);
        let spans: Vec<(Role, &str, u32, u32)> = s
            .iter()
            .map(|g| (g.role, g.episode_id.as_str(), g.from, g.to))
            .collect();
        // 3..=5 and 4..=6 overlap, 6..=8 touches; 10..=12 stands apart.
        assert_eq!(
            spans,
            vec![
                (Role::Target, "a", 0, 2),
                (Role::Retrieved, "a", 3, 8),
                (Role::Retrieved, "a", 10, 12),
                (Role::Retrieved, "b", 0, 2),
            ]
        );
        assert_eq!(s[1].best(), (Some(1), Some(1.0)));
        assert_eq!(s[1].rows.len(), 3);
    }

    #[test]
    fn nested_lists_keep_row_major_order() {
        let a = nested_lists((0..8).map(|v| v as f32).collect(), &[2, 2, 1, 2]);
        let outer = a.as_list::<i32>();
        assert_eq!(outer.len(), 2);
        let second = outer.value(1);
        let rows = second.as_list::<i32>();
        let cell = rows.value(1);
        let cell = cell.as_list::<i32>().value(0);
        let values = cell.as_primitive::<arrow::datatypes::Float32Type>();
        assert_eq!(values.values(), &[6.0, 7.0]);
    }
}
