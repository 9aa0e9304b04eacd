//! LeRobot v3.0 datasets as a source: `meta/info.json` (features, fps, splits, data path),
//! `meta/tasks.parquet` (the task texts), `meta/episodes/` (each episode's frames range) and the
//! data files `data/chunk-CCC/file-FFF.parquet`, read into the canonical `frames` and
//! `episodes` rows.
//!
//! Mapping: `observation.state` -> `state`, `action` -> `action`, the task text ->
//! `language`, `fps` -> `control_hz`, `frame_index` -> `step`, `next.reward` -> `reward` and
//! `next.done` -> `is_terminal` where present; an `image` feature becomes a camera column (the
//! encoded bytes as stored); every other feature is kept under its own name. The episode id is
//! `episode_<episode_index, 6 digits>`, LeRobot's own identity of the episode. Cameras stored as
//! MP4 video (`dtype: video`) are refused, naming the feature and its codec.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array,
    RecordBatch, StringArray, StructArray, UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Int64Type, Schema};
use serde_json::Value;

use crate::schema;
use crate::sources::image;

/// The mapping name recorded in `episodes.mapping` and the frames footer.
pub const MAPPING: &str = "lerobot";
/// LeRobot's format major version this reader knows (`codebase_version` `v3.x`).
const CODEBASE_MAJOR: &str = "v3.";
/// Columns LeRobot writes for every frame that map onto canonical columns (consumed, not kept).
const CONSUMED: [&str; 8] = [
    "index",
    "episode_index",
    "frame_index",
    "task_index",
    "observation.state",
    "action",
    "next.reward",
    "next.done",
];

/// Errors reading a LeRobot dataset; each names the file (and the feature or row).
#[derive(Debug, thiserror::Error)]
pub enum LeRobotError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Bad { path: PathBuf, message: String },
}

fn bad(path: &Path, message: impl Into<String>) -> LeRobotError {
    LeRobotError::Bad {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// One feature of `info.json`.
#[derive(Debug, Clone)]
pub struct Feature {
    pub dtype: String,
    pub shape: Vec<usize>,
}

/// An episode's row of `meta/episodes`.
#[derive(Debug, Clone)]
pub struct EpisodeMeta {
    pub length: u64,
    pub tasks: Vec<String>,
}

/// A LeRobot v3.0 dataset folder, its metadata read.
#[derive(Debug, Clone)]
pub struct LeRobotDataset {
    pub dir: PathBuf,
    pub fps: f64,
    pub features: BTreeMap<String, Feature>,
    /// Task text by `task_index`.
    pub tasks: HashMap<i64, String>,
    pub episodes: HashMap<i64, EpisodeMeta>,
    /// (first episode, end episode, split name) from `info.json`'s `splits`.
    pub splits: Vec<(i64, i64, String)>,
    /// The data files, relative to `dir`, sorted.
    pub data_files: Vec<String>,
}

fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>, LeRobotError> {
    let file = std::fs::File::open(path).map_err(|source| LeRobotError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let reader =
        crate::store::parquet::reader_builder(crate::store::parquet::ParquetInput::File(file))
            .and_then(|b| b.build())
            .map_err(|e| bad(path, e.to_string()))?;
    reader
        .map(|b| b.map_err(|e| bad(path, e.to_string())))
        .collect()
}

fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>, LeRobotError> {
    let mut out = Vec::new();
    let chunks = std::fs::read_dir(dir).map_err(|source| LeRobotError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    for c in chunks.flatten() {
        if !c.path().is_dir() {
            continue;
        }
        let files = std::fs::read_dir(c.path()).map_err(|source| LeRobotError::Io {
            path: c.path(),
            source,
        })?;
        out.extend(
            files
                .flatten()
                .map(|f| f.path())
                .filter(|p| p.extension().is_some_and(|x| x == "parquet")),
        );
    }
    out.sort();
    Ok(out)
}

impl LeRobotDataset {
    /// Reads the metadata of the dataset at `dir`: a clear error for another major version, a
    /// missing file, or a video camera.
    pub fn open(dir: &Path) -> Result<Self, LeRobotError> {
        let info_path = dir.join("meta/info.json");
        let text = std::fs::read_to_string(&info_path).map_err(|source| LeRobotError::Io {
            path: info_path.clone(),
            source,
        })?;
        let info: Value =
            serde_json::from_str(&text).map_err(|e| bad(&info_path, e.to_string()))?;
        let version = info["codebase_version"].as_str().unwrap_or("");
        if !version.starts_with(CODEBASE_MAJOR) {
            return Err(bad(
                &info_path,
                format!("codebase_version {version:?}: flowret reads LeRobot v3.x datasets (convert a v2.1 one with lerobot's convert_dataset_v21_to_v30)"),
            ));
        }
        let fps = info["fps"]
            .as_f64()
            .filter(|f| *f > 0.0)
            .ok_or_else(|| bad(&info_path, "no positive \"fps\""))?;
        let mut features = BTreeMap::new();
        let listed = info["features"]
            .as_object()
            .ok_or_else(|| bad(&info_path, "no \"features\" object"))?;
        for (name, f) in listed {
            let dtype = f["dtype"].as_str().unwrap_or("").to_string();
            if dtype == "video" {
                let codec = f["info"]["video.codec"].as_str().unwrap_or("unknown codec");
                return Err(bad(
                    &info_path,
                    format!("camera {name:?} is stored as MP4 video ({codec}); flowret reads LeRobot cameras stored as images (dtype \"image\") only"),
                ));
            }
            let shape = f["shape"]
                .as_array()
                .map(|s| {
                    s.iter()
                        .filter_map(Value::as_u64)
                        .map(|d| d as usize)
                        .collect()
                })
                .unwrap_or_default();
            features.insert(name.clone(), Feature { dtype, shape });
        }
        let mut splits = Vec::new();
        if let Some(s) = info["splits"].as_object() {
            for (name, range) in s {
                let parsed = range.as_str().and_then(|r| {
                    let (a, b) = r.split_once(':')?;
                    Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
                });
                let Some((a, b)) = parsed else {
                    return Err(bad(
                        &info_path,
                        format!("split {name:?}: {range} is not \"first:end\""),
                    ));
                };
                splits.push((a, b, name.clone()));
            }
        }
        let tasks_path = dir.join("meta/tasks.parquet");
        let mut tasks = HashMap::new();
        for b in read_parquet(&tasks_path)? {
            let index = b
                .column_by_name("task_index")
                .and_then(|c| arrow::compute::cast(c, &DataType::Int64).ok())
                .ok_or_else(|| bad(&tasks_path, "no integer \"task_index\" column"))?;
            let index = index.as_primitive::<Int64Type>();
            // The task text is the pandas index: the column the pandas metadata names, else
            // the one text column.
            let text_column = pandas_index(b.schema_ref())
                .or_else(|| {
                    b.schema()
                        .fields()
                        .iter()
                        .find(|f| matches!(f.data_type(), DataType::Utf8 | DataType::LargeUtf8))
                        .map(|f| f.name().clone())
                })
                .ok_or_else(|| bad(&tasks_path, "no task text column"))?;
            let text = b
                .column_by_name(&text_column)
                .and_then(|c| arrow::compute::cast(c, &DataType::Utf8).ok())
                .ok_or_else(|| bad(&tasks_path, format!("no text column {text_column:?}")))?;
            let text = text.as_string::<i32>();
            for i in 0..b.num_rows() {
                tasks.insert(index.value(i), text.value(i).to_string());
            }
        }
        let mut episodes = HashMap::new();
        for path in parquet_files(&dir.join("meta/episodes"))? {
            for b in read_parquet(&path)? {
                let int = |name: &str| -> Result<ArrayRef, LeRobotError> {
                    b.column_by_name(name)
                        .and_then(|c| arrow::compute::cast(c, &DataType::Int64).ok())
                        .ok_or_else(|| bad(&path, format!("no integer {name:?} column")))
                };
                let (index, length) = (int("episode_index")?, int("length")?);
                let (index, length) = (
                    index.as_primitive::<Int64Type>(),
                    length.as_primitive::<Int64Type>(),
                );
                let task_lists = b.column_by_name("tasks").and_then(|c| {
                    arrow::compute::cast(
                        c,
                        &DataType::List(Arc::new(Field::new_list_field(DataType::Utf8, true))),
                    )
                    .ok()
                });
                for i in 0..b.num_rows() {
                    let tasks = task_lists
                        .as_ref()
                        .map(|l| {
                            let v = l.as_list::<i32>().value(i);
                            let v = v.as_string::<i32>();
                            v.iter().flatten().map(str::to_string).collect()
                        })
                        .unwrap_or_default();
                    episodes.insert(
                        index.value(i),
                        EpisodeMeta {
                            length: length.value(i).max(0) as u64,
                            tasks,
                        },
                    );
                }
            }
        }
        let data_dir = dir.join("data");
        let data_files = parquet_files(&data_dir)?
            .into_iter()
            .filter_map(|p| {
                p.strip_prefix(dir)
                    .ok()
                    .map(|r| r.to_string_lossy().to_string())
            })
            .collect::<Vec<_>>();
        if data_files.is_empty() {
            return Err(bad(
                &data_dir,
                "no data files (data/chunk-*/file-*.parquet)",
            ));
        }
        Ok(LeRobotDataset {
            dir: dir.to_path_buf(),
            fps,
            features,
            tasks,
            episodes,
            splits,
            data_files,
        })
    }

    fn split_of(&self, episode: i64) -> &str {
        self.splits
            .iter()
            .find(|(a, b, _)| (*a..*b).contains(&episode))
            .map(|s| s.2.as_str())
            .unwrap_or("train")
    }

    /// The camera features, in `info.json`'s (sorted) order.
    pub fn cameras(&self) -> Vec<&str> {
        self.features
            .iter()
            .filter(|(_, f)| f.dtype == "image")
            .map(|(n, _)| n.as_str())
            .collect()
    }

    /// The frames and episode rows of every episode of one data file (`rel`, as listed), in
    /// the file's order, one pair of batches per episode.
    pub fn read_data_file(
        &self,
        rel: &str,
    ) -> Result<Vec<(RecordBatch, RecordBatch)>, LeRobotError> {
        let path = self.dir.join(rel);
        let batches = read_parquet(&path)?;
        if batches.is_empty() {
            return Ok(vec![]);
        }
        let all = arrow::compute::concat_batches(&batches[0].schema(), &batches)
            .map_err(|e| bad(&path, e.to_string()))?;
        let episode = all
            .column_by_name("episode_index")
            .and_then(|c| arrow::compute::cast(c, &DataType::Int64).ok())
            .ok_or_else(|| bad(&path, "no integer \"episode_index\" column"))?;
        let episode = episode.as_primitive::<Int64Type>().clone();
        let mut out = Vec::new();
        let mut start = 0usize;
        while start < all.num_rows() {
            let e = episode.value(start);
            let mut end = start + 1;
            while end < all.num_rows() && episode.value(end) == e {
                end += 1;
            }
            let rows = all.slice(start, end - start);
            out.push(self.episode_batches(&path, rel, e, start as u64, &rows)?);
            start = end;
        }
        Ok(out)
    }

    fn episode_batches(
        &self,
        path: &Path,
        rel: &str,
        episode: i64,
        offset: u64,
        rows: &RecordBatch,
    ) -> Result<(RecordBatch, RecordBatch), LeRobotError> {
        let t = rows.num_rows();
        let at = |m: String| bad(path, format!("episode {episode} (rows from {offset}): {m}"));
        let meta = self.episodes.get(&episode);
        if let Some(m) = meta {
            if m.length != t as u64 {
                return Err(at(format!(
                    "{t} rows, meta/episodes says {} (an episode lies whole in one data file)",
                    m.length
                )));
            }
        }
        let frame_index = rows
            .column_by_name("frame_index")
            .and_then(|c| arrow::compute::cast(c, &DataType::Int64).ok())
            .ok_or_else(|| at("no integer \"frame_index\" column".into()))?;
        let frame_index = frame_index.as_primitive::<Int64Type>();
        if let Some(i) = (0..t).find(|&i| frame_index.value(i) != i as i64) {
            return Err(at(format!(
                "row {i} has frame_index {}, not {i}",
                frame_index.value(i)
            )));
        }
        let task_text = |i: usize| -> Option<String> {
            let c = rows.column_by_name("task_index")?;
            let c = arrow::compute::cast(c, &DataType::Int64).ok()?;
            let v = c.as_primitive::<Int64Type>();
            v.is_valid(i)
                .then(|| self.tasks.get(&v.value(i)).cloned())
                .flatten()
        };
        let language: Vec<Option<String>> = (0..t)
            .map(|i| task_text(i).or_else(|| meta.and_then(|m| m.tasks.first().cloned())))
            .collect();
        let episode_id = format!("episode_{episode:06}");
        let split = self.split_of(episode).to_string();
        let flags = |f: &dyn Fn(usize) -> bool| -> ArrayRef {
            Arc::new(BooleanArray::from((0..t).map(f).collect::<Vec<_>>()))
        };
        let terminal: ArrayRef = match rows.column_by_name("next.done") {
            Some(c) => arrow::compute::cast(c, &DataType::Boolean)
                .map_err(|e| at(format!("next.done: {e}")))?,
            None => flags(&|_| false),
        };
        let reward: ArrayRef = match rows.column_by_name("next.reward") {
            Some(c) => arrow::compute::cast(c, &DataType::Float32)
                .map_err(|e| at(format!("next.reward: {e}")))?,
            None => arrow::array::new_null_array(&DataType::Float32, t),
        };
        let mut fields = schema::frame_key_fields();
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec![split.as_str(); t])),
            Arc::new(StringArray::from(vec![episode_id.as_str(); t])),
            Arc::new(UInt32Array::from_iter_values(0..t as u32)),
            Arc::new(UInt32Array::from(vec![t as u32; t])),
            flags(&|i| i == 0),
            flags(&|i| i + 1 == t),
            terminal,
            reward,
            arrow::array::new_null_array(&DataType::Float32, t),
            Arc::new(StringArray::from(language.clone())),
        ];
        for (feature, column) in [("observation.state", "state"), ("action", "action")] {
            if let Some(c) = rows.column_by_name(feature) {
                let v = f32_vectors(c).map_err(|m| at(format!("{feature}: {m}")))?;
                fields.push(Field::new(column, v.data_type().clone(), false));
                cols.push(v);
            }
        }
        let cameras = self.cameras();
        for cam in &cameras {
            let c = rows
                .column_by_name(cam)
                .ok_or_else(|| at(format!("no column for camera {cam:?}")))?;
            let s = c.as_any().downcast_ref::<StructArray>().ok_or_else(|| {
                at(format!(
                    "camera {cam:?} is {}, not struct<bytes, path>",
                    c.data_type()
                ))
            })?;
            let bytes = s
                .column_by_name("bytes")
                .and_then(|b| arrow::compute::cast(b, &DataType::Binary).ok())
                .ok_or_else(|| at(format!("camera {cam:?} has no bytes field")))?;
            let bytes = bytes.as_binary::<i32>();
            let mut formats = Vec::with_capacity(t);
            let mut heights = Vec::with_capacity(t);
            let mut widths = Vec::with_capacity(t);
            for i in 0..t {
                if bytes.is_null(i) || bytes.value(i).is_empty() {
                    return Err(at(format!(
                        "row {i}: camera {cam:?} has no embedded picture (a path-only image; embed the images first)"
                    )));
                }
                let h = image::sniff(bytes.value(i));
                formats.push(h.format.as_str());
                heights.push(h.size.map(|s| s.0));
                widths.push(h.size.map(|s| s.1));
            }
            fields.push(Field::new(*cam, schema::image_type(), false).with_metadata(
                HashMap::from([(schema::META_SOURCE_KEY.to_string(), cam.to_string())]),
            ));
            cols.push(Arc::new(StructArray::new(
                schema::image_fields(),
                vec![
                    Arc::new(BinaryArray::from_iter_values(
                        (0..t).map(|i| bytes.value(i)),
                    )),
                    Arc::new(StringArray::from(formats)),
                    Arc::new(UInt32Array::from(heights)),
                    Arc::new(UInt32Array::from(widths)),
                ],
                None,
            )));
        }
        for (i, f) in rows.schema().fields().iter().enumerate() {
            let name = f.name().as_str();
            if CONSUMED.contains(&name) || cameras.contains(&name) {
                continue;
            }
            let kept = if fields.iter().any(|x| x.name() == name) {
                format!("source/{name}")
            } else {
                name.to_string()
            };
            fields.push(Field::new(kept, f.data_type().clone(), true).with_metadata(
                HashMap::from([(schema::META_SOURCE_KEY.to_string(), name.to_string())]),
            ));
            cols.push(rows.column(i).clone());
        }
        let mut md = schema::table_metadata("frames");
        md.insert(
            "flowret.mapping".into(),
            serde_json::json!({"name": MAPPING, "control_hz": self.fps}).to_string(),
        );
        let frames = RecordBatch::try_new(Arc::new(Schema::new_with_metadata(fields, md)), cols)
            .map_err(|e| at(e.to_string()))?;
        let first_language = language.iter().flatten().find(|l| !l.is_empty()).cloned();
        let efields = schema::episode_key_fields();
        let ecols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec![split.as_str()])),
            Arc::new(StringArray::from(vec![episode_id.as_str()])),
            Arc::new(StringArray::from(vec![rel])),
            Arc::new(UInt64Array::from(vec![episode.max(0) as u64])),
            Arc::new(UInt64Array::from(vec![offset])),
            Arc::new(UInt32Array::from(vec![t as u32])),
            Arc::new(StringArray::from(vec![first_language])),
            Arc::new(StringArray::from(vec![MAPPING])),
            Arc::new(Float32Array::from(vec![self.fps as f32])),
        ];
        let episodes = RecordBatch::try_new(
            Arc::new(Schema::new_with_metadata(
                efields,
                schema::table_metadata("episodes"),
            )),
            ecols,
        )
        .map_err(|e| at(e.to_string()))?;
        Ok((frames, episodes))
    }
}

/// The column `pandas` metadata names the index (LeRobot's tasks file keeps the task text there).
fn pandas_index(schema: &arrow::datatypes::SchemaRef) -> Option<String> {
    let md: Value = serde_json::from_str(schema.metadata().get("pandas")?).ok()?;
    md["index_columns"]
        .as_array()?
        .iter()
        .find_map(|c| c.as_str())
        .map(str::to_string)
}

/// A feature of float vectors (fixed-size or variable lists of one length, f32 or f64) as the
/// canonical `FixedSizeList<Float32, n>`.
fn f32_vectors(c: &ArrayRef) -> Result<ArrayRef, String> {
    let (values, n): (ArrayRef, usize) = match c.data_type() {
        DataType::FixedSizeList(_, n) => {
            let l = c.as_fixed_size_list();
            if l.null_count() > 0 {
                return Err("a NULL row".into());
            }
            let start = l.offset() * *n as usize;
            (l.values().slice(start, l.len() * *n as usize), *n as usize)
        }
        DataType::List(_) => {
            let l = c.as_list::<i32>();
            if l.null_count() > 0 {
                return Err("a NULL row".into());
            }
            let offsets = l.value_offsets();
            let n = if l.is_empty() {
                0
            } else {
                (offsets[1] - offsets[0]) as usize
            };
            if offsets.windows(2).any(|w| (w[1] - w[0]) as usize != n) {
                return Err("rows of different lengths".into());
            }
            let start = offsets[0] as usize;
            (l.values().slice(start, l.len() * n), n)
        }
        DataType::Float32 | DataType::Float64 => (c.clone(), 1),
        other => return Err(format!("{other} is not a float vector")),
    };
    let values = arrow::compute::cast(&values, &DataType::Float32).map_err(|e| e.to_string())?;
    if values.null_count() > 0 {
        return Err("a NULL value".into());
    }
    let values = values
        .as_primitive::<arrow::datatypes::Float32Type>()
        .clone();
    Ok(Arc::new(FixedSizeListArray::new(
        Arc::new(Field::new_list_field(DataType::Float32, true)),
        n as i32,
        Arc::new(values),
        None,
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float_vectors_of_either_list_type_become_fixed_lists_of_f32() {
        let list =
            arrow::array::ListArray::from_iter_primitive::<arrow::datatypes::Float64Type, _, _>(
                vec![
                    Some(vec![Some(1.0), Some(2.0)]),
                    Some(vec![Some(3.0), Some(4.0)]),
                ],
            );
        let out = f32_vectors(&(Arc::new(list) as ArrayRef)).unwrap();
        let out = out.as_fixed_size_list();
        assert_eq!(out.value_length(), 2);
        let v = out.values().as_primitive::<arrow::datatypes::Float32Type>();
        assert_eq!(v.values(), &[1.0, 2.0, 3.0, 4.0]);
        let ragged =
            arrow::array::ListArray::from_iter_primitive::<arrow::datatypes::Float32Type, _, _>(
                vec![Some(vec![Some(1.0)]), Some(vec![Some(3.0), Some(4.0)])],
            );
        assert!(f32_vectors(&(Arc::new(ragged) as ArrayRef)).is_err());
    }
}
