//! TFDS dataset metadata: `features.json` (the feature tree) and `dataset_info.json` (name,
//! file format, splits and shards), as TensorFlow Datasets writes them beside the shards.
//!
//! The feature tree is flattened the way TFDS flattens it into `tf.train.Example` keys
//! (`steps/observation/image_0`), keeping each leaf's kind, dtype, shape and encoding, because a
//! key alone cannot be split back into a tree (names may themselves contain `/`).

use std::path::{Path, PathBuf};

use serde_json::Value;

/// Errors in TFDS metadata files. Each names the file and, where it applies, the feature key.
#[derive(Debug, thiserror::Error)]
pub enum MetadataError {
    /// The file could not be read.
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The file is not valid JSON.
    #[error("{path}: malformed JSON: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    /// The JSON is valid but does not describe what it should.
    #[error("{path}: {what}")]
    Invalid { path: PathBuf, what: String },
    /// The dataset is stored in a container flowret does not read.
    #[error("{path}: fileFormat is '{format}'; flowret reads 'tfrecord' shards only (array_record and riegeli need their own readers)")]
    UnsupportedFileFormat { path: PathBuf, format: String },
}

/// Element type of a tensor feature, as named in `features.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    Bool,
    Int8,
    Int16,
    Int32,
    Int64,
    Uint8,
    Uint16,
    Uint32,
    Uint64,
    Float16,
    Float32,
    Float64,
    String,
}

impl Dtype {
    fn parse(s: &str) -> Option<Dtype> {
        Some(match s {
            "bool" => Dtype::Bool,
            "int8" => Dtype::Int8,
            "int16" => Dtype::Int16,
            "int32" => Dtype::Int32,
            "int64" => Dtype::Int64,
            "uint8" => Dtype::Uint8,
            "uint16" => Dtype::Uint16,
            "uint32" => Dtype::Uint32,
            "uint64" => Dtype::Uint64,
            "float16" => Dtype::Float16,
            "float32" => Dtype::Float32,
            "float64" => Dtype::Float64,
            "string" | "object" => Dtype::String,
            _ => return None,
        })
    }

    /// Size in bytes of one element in `ndarray.tobytes()` form (bytes/zlib encodings).
    pub fn byte_width(self) -> Option<usize> {
        Some(match self {
            Dtype::Bool | Dtype::Int8 | Dtype::Uint8 => 1,
            Dtype::Int16 | Dtype::Uint16 | Dtype::Float16 => 2,
            Dtype::Int32 | Dtype::Uint32 | Dtype::Float32 => 4,
            Dtype::Int64 | Dtype::Uint64 | Dtype::Float64 => 8,
            Dtype::String => return None,
        })
    }

    /// True for floating-point dtypes.
    pub fn is_float(self) -> bool {
        matches!(self, Dtype::Float16 | Dtype::Float32 | Dtype::Float64)
    }
}

/// How TFDS serialized a tensor (`tensor_feature.Encoding`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// Numeric lists (`float_list` / `int64_list`), bools and ints as int64, floats as float32.
    None,
    /// One `bytes_list` entry per example (per step inside `steps`): `ndarray.tobytes()`.
    Bytes,
    /// As `Bytes`, zlib-compressed.
    Zlib,
}

/// What a leaf feature is.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum FeatureType {
    /// `Tensor` or `Scalar` (and `ClassLabel`, an int64 scalar).
    Tensor {
        dtype: Dtype,
        /// Dimensions; `None` for a dynamic (`-1`) dimension.
        shape: Vec<Option<usize>>,
        encoding: Encoding,
    },
    /// `Image`: one encoded picture per step.
    Image {
        shape: Vec<Option<usize>>,
        dtype: Dtype,
        encoding_format: Option<String>,
    },
    /// `Text`: one UTF-8 string per step.
    Text,
}

/// Whether a feature has one value per episode or one per step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Level {
    Episode,
    Step,
}

/// One leaf of the feature tree.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FeatureSpec {
    /// The flat `tf.train.Example` key, e.g. `steps/observation/image_0`.
    pub key: String,
    /// Per step (inside the `steps` dataset) or per episode.
    pub level: Level,
    /// Kind, dtype, shape, encoding.
    #[serde(flatten)]
    pub ty: FeatureType,
    /// The node's description, if any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

impl FeatureSpec {
    /// Number of list entries one step (or the episode) contributes on the wire, or `None`
    /// when a dynamic dimension makes it unknowable.
    pub fn entries_per_item(&self) -> Option<usize> {
        match &self.ty {
            FeatureType::Image { .. } | FeatureType::Text => Some(1),
            FeatureType::Tensor {
                encoding: Encoding::Bytes | Encoding::Zlib,
                ..
            } => Some(1),
            FeatureType::Tensor { shape, .. } => shape
                .iter()
                .try_fold(1usize, |acc, d| d.and_then(|d| acc.checked_mul(d))),
        }
    }
}

/// The flattened feature tree of one dataset.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FeaturesSpec {
    /// Leaves sorted by key.
    pub features: Vec<FeatureSpec>,
}

impl FeaturesSpec {
    /// Reads and flattens `features.json`.
    pub fn from_file(path: &Path) -> Result<Self, MetadataError> {
        let text = std::fs::read(path).map_err(|source| MetadataError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json(&text, path)
    }

    /// Flattens the JSON text of a `features.json`; `path` is used in error messages.
    pub fn from_json(text: &[u8], path: &Path) -> Result<Self, MetadataError> {
        let root: Value = serde_json::from_slice(text).map_err(|source| MetadataError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        let invalid = |what: String| MetadataError::Invalid {
            path: path.to_path_buf(),
            what,
        };
        if root.get("type").is_some() && root.get("content").is_some() {
            return Err(invalid(
                "legacy TFDS features.json layout (\"type\"/\"content\"); regenerate the dataset with TFDS 4 or later".into(),
            ));
        }
        let mut features = Vec::new();
        walk(&root, "", Level::Episode, &mut features).map_err(invalid)?;
        if features.is_empty() {
            return Err(invalid("no features found in the feature tree".into()));
        }
        features.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(FeaturesSpec { features })
    }

    /// The leaf with this flat key.
    pub fn get(&self, key: &str) -> Option<&FeatureSpec> {
        self.features
            .binary_search_by(|f| f.key.as_str().cmp(key))
            .ok()
            .map(|i| &self.features[i])
    }
}

fn join(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}/{name}")
    }
}

fn parse_shape(node: &Value, key: &str) -> Result<Vec<Option<usize>>, String> {
    let dims = match node.get("shape").and_then(|s| s.get("dimensions")) {
        None => return Ok(vec![]),
        Some(Value::Array(d)) => d,
        Some(_) => return Err(format!("{key}: shape.dimensions is not a list")),
    };
    dims.iter()
        .map(|d| {
            let n: i64 = match d {
                Value::String(s) => s
                    .parse()
                    .map_err(|_| format!("{key}: bad dimension {s:?}"))?,
                Value::Number(n) => n
                    .as_i64()
                    .ok_or_else(|| format!("{key}: bad dimension {n}"))?,
                other => return Err(format!("{key}: bad dimension {other}")),
            };
            if n == 0 {
                return Err(format!(
                    "{key}: dimension 0 (a tensor that holds no values)"
                ));
            }
            Ok(usize::try_from(n).ok())
        })
        .collect()
}

fn walk(node: &Value, key: &str, level: Level, out: &mut Vec<FeatureSpec>) -> Result<(), String> {
    let class = node
        .get("pythonClassName")
        .and_then(Value::as_str)
        .unwrap_or("");
    let description = node
        .get("description")
        .and_then(Value::as_str)
        .map(str::to_string);
    let name = if key.is_empty() { "<root>" } else { key };
    if let Some(dict) = node.get("featuresDict") {
        let children = dict
            .get("features")
            .and_then(Value::as_object)
            .ok_or_else(|| format!("{name}: featuresDict has no features object"))?;
        for (child, sub) in children {
            walk(sub, &join(key, child), level, out)?;
        }
        return Ok(());
    }
    if let Some(seq) = node.get("sequence") {
        if level == Level::Step {
            return Err(format!(
                "{name}: nested sequence inside steps (ragged features) is not supported"
            ));
        }
        let feature = seq
            .get("feature")
            .ok_or_else(|| format!("{name}: sequence has no feature"))?;
        return walk(feature, key, Level::Step, out);
    }
    let ty = if let Some(t) = node.get("tensor") {
        let dtype_s = t.get("dtype").and_then(Value::as_str).unwrap_or("");
        let dtype =
            Dtype::parse(dtype_s).ok_or_else(|| format!("{name}: unknown dtype {dtype_s:?}"))?;
        let encoding = match t.get("encoding").and_then(Value::as_str).unwrap_or("none") {
            "none" => Encoding::None,
            "bytes" => Encoding::Bytes,
            "zlib" => Encoding::Zlib,
            other => return Err(format!("{name}: unknown tensor encoding {other:?}")),
        };
        FeatureType::Tensor {
            dtype,
            shape: parse_shape(t, name)?,
            encoding,
        }
    } else if let Some(img) = node.get("image") {
        let dtype_s = img.get("dtype").and_then(Value::as_str).unwrap_or("uint8");
        let dtype =
            Dtype::parse(dtype_s).ok_or_else(|| format!("{name}: unknown dtype {dtype_s:?}"))?;
        FeatureType::Image {
            shape: parse_shape(img, name)?,
            dtype,
            encoding_format: img
                .get("encodingFormat")
                .and_then(Value::as_str)
                .map(str::to_string),
        }
    } else if node.get("text").is_some() {
        FeatureType::Text
    } else if node.get("classLabel").is_some() {
        FeatureType::Tensor {
            dtype: Dtype::Int64,
            shape: vec![],
            encoding: Encoding::None,
        }
    } else {
        return Err(format!("{name}: unsupported feature class {class:?}"));
    };
    if key.is_empty() {
        return Err("the root of the feature tree is a leaf, not a FeaturesDict".into());
    }
    let spec = FeatureSpec {
        key: key.to_string(),
        level,
        ty,
        description,
    };
    if let FeatureType::Tensor { shape, .. } = &spec.ty {
        if shape.iter().all(Option::is_some) && spec.entries_per_item().is_none() {
            return Err(format!(
                "{name}: shape {:?} holds more values per step than can be addressed",
                shape.iter().flatten().collect::<Vec<_>>()
            ));
        }
    }
    if spec.entries_per_item().is_none() {
        return Err(format!(
            "{name}: tensor with a dynamic dimension and encoding 'none' cannot be split into steps"
        ));
    }
    out.push(spec);
    Ok(())
}

/// One split of `dataset_info.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SplitInfo {
    /// Split name (`train`, `val`, ...).
    pub name: String,
    /// Episodes per shard; as many entries as shards.
    pub shard_lengths: Vec<u64>,
    /// File name template (TFDS default when absent).
    pub filepath_template: String,
}

/// The parts of `dataset_info.json` ingest needs.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DatasetInfo {
    /// Dataset name: the shard file prefix, which need not match the folder name.
    pub name: String,
    /// Version string.
    pub version: Option<String>,
    /// Container format (`tfrecord`).
    pub file_format: String,
    /// Splits in file order.
    pub splits: Vec<SplitInfo>,
}

/// TFDS's `DEFAULT_FILENAME_TEMPLATE` (`tensorflow_datasets/core/naming.py`).
pub const DEFAULT_FILEPATH_TEMPLATE: &str = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}";

/// One shard a split expects on disk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShardFile {
    /// Split the shard belongs to.
    pub split: String,
    /// File name inside the version directory.
    pub file_name: String,
    /// Episodes the metadata says it holds.
    pub expected_episodes: Option<u64>,
}

fn json_u64(v: &Value) -> Option<u64> {
    match v {
        Value::String(s) => s.parse().ok(),
        Value::Number(n) => n.as_u64(),
        _ => None,
    }
}

/// The most shards a split may list by count alone (`numShards`, no `shardLengths`): the
/// count sizes a list before any shard is seen, so an absurd one must not become an
/// allocation. TFDS aims at shards of about 1 GiB at most; a million of them is a petabyte
/// split, where DROID 1.0.1 has 2,048.
pub const MAX_SHARDS_PER_SPLIT: u64 = 1_000_000;

impl DatasetInfo {
    /// Reads `dataset_info.json`, refusing containers other than TFRecord.
    pub fn from_file(path: &Path) -> Result<Self, MetadataError> {
        let text = std::fs::read(path).map_err(|source| MetadataError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json(&text, path)
    }

    /// Parses the text of `dataset_info.json` (`path` names it in errors), refusing containers
    /// other than TFRecord.
    pub fn from_json(text: &[u8], path: &Path) -> Result<Self, MetadataError> {
        let root: Value = serde_json::from_slice(text).map_err(|source| MetadataError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        let invalid = |what: &str| MetadataError::Invalid {
            path: path.to_path_buf(),
            what: what.into(),
        };
        let name = root
            .get("name")
            .and_then(Value::as_str)
            .ok_or_else(|| invalid("missing \"name\""))?
            .to_string();
        let file_format = root
            .get("fileFormat")
            .and_then(Value::as_str)
            .unwrap_or("tfrecord")
            .to_string();
        if file_format != "tfrecord" {
            return Err(MetadataError::UnsupportedFileFormat {
                path: path.to_path_buf(),
                format: file_format,
            });
        }
        let splits_v = root
            .get("splits")
            .and_then(Value::as_array)
            .ok_or_else(|| invalid("missing \"splits\" list"))?;
        let mut splits = Vec::new();
        for s in splits_v {
            let split = s
                .get("name")
                .and_then(Value::as_str)
                .ok_or_else(|| invalid("a split has no \"name\""))?;
            let mut shard_lengths = Vec::new();
            for v in s
                .get("shardLengths")
                .and_then(Value::as_array)
                .map(Vec::as_slice)
                .unwrap_or(&[])
            {
                shard_lengths.push(json_u64(v).ok_or_else(|| {
                    invalid(&format!("split {split}: bad shardLengths entry {v}"))
                })?);
            }
            if shard_lengths.is_empty() {
                // Older TFDS releases recorded only a shard count.
                if let Some(n) = s.get("numShards").and_then(json_u64) {
                    if n > MAX_SHARDS_PER_SPLIT {
                        return Err(invalid(&format!(
                            "split {split}: numShards {n} is more than {MAX_SHARDS_PER_SPLIT}"
                        )));
                    }
                    shard_lengths = vec![u64::MAX; n as usize];
                }
            }
            splits.push(SplitInfo {
                name: split.to_string(),
                shard_lengths,
                filepath_template: s
                    .get("filepathTemplate")
                    .and_then(Value::as_str)
                    .unwrap_or(DEFAULT_FILEPATH_TEMPLATE)
                    .to_string(),
            });
        }
        Ok(DatasetInfo {
            name,
            version: root
                .get("version")
                .and_then(Value::as_str)
                .map(str::to_string),
            file_format,
            splits,
        })
    }

    /// Every shard file the metadata lists, split by split, in shard order.
    pub fn shard_files(&self) -> Vec<ShardFile> {
        let mut out = Vec::new();
        for split in &self.splits {
            let n = split.shard_lengths.len();
            for (i, len) in split.shard_lengths.iter().enumerate() {
                let file_name = split
                    .filepath_template
                    .replace("{DATASET}", &self.name)
                    .replace("{SPLIT}", &split.name)
                    .replace("{FILEFORMAT}", &self.file_format)
                    .replace("{SHARD_X_OF_Y}", &format!("{i:05}-of-{n:05}"))
                    .replace("{SHARD_INDEX}", &format!("{i:05}"))
                    .replace("{NUM_SHARDS}", &format!("{n:05}"));
                out.push(ShardFile {
                    split: split.name.clone(),
                    file_name,
                    expected_episodes: (*len != u64::MAX).then_some(*len),
                });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flattens_nested_tree_with_levels() {
        let json = br#"{"pythonClassName":"x.FeaturesDict","featuresDict":{"features":{
            "steps":{"pythonClassName":"x.Dataset","sequence":{"length":"-1","feature":{
                "pythonClassName":"x.FeaturesDict","featuresDict":{"features":{
                    "action":{"tensor":{"shape":{"dimensions":["7"]},"dtype":"float64","encoding":"none"}},
                    "observation":{"featuresDict":{"features":{
                        "image_0":{"image":{"shape":{"dimensions":["64","64","3"]},"dtype":"uint8"}}}}},
                    "is_first":{"tensor":{"shape":{},"dtype":"bool","encoding":"none"}},
                    "language_instruction":{"text":{}}}}}}},
            "episode_metadata":{"featuresDict":{"features":{
                "file_path":{"text":{}, "description":"Path"}}}}}}}"#;
        let spec = FeaturesSpec::from_json(json, Path::new("features.json")).unwrap();
        let keys: Vec<_> = spec
            .features
            .iter()
            .map(|f| (f.key.as_str(), f.level))
            .collect();
        assert_eq!(
            keys,
            vec![
                ("episode_metadata/file_path", Level::Episode),
                ("steps/action", Level::Step),
                ("steps/is_first", Level::Step),
                ("steps/language_instruction", Level::Step),
                ("steps/observation/image_0", Level::Step),
            ]
        );
        assert_eq!(
            spec.get("steps/action").unwrap().entries_per_item(),
            Some(7)
        );
        assert_eq!(
            spec.get("steps/observation/image_0")
                .unwrap()
                .entries_per_item(),
            Some(1)
        );
    }

    #[test]
    fn a_shard_count_no_split_could_hold_is_refused_before_any_allocation() {
        let info = |n: u64| {
            format!(r#"{{"name": "x", "splits": [{{"name": "train", "numShards": "{n}"}}]}}"#)
        };
        let path = Path::new("/d/dataset_info.json");
        let ok = DatasetInfo::from_json(info(MAX_SHARDS_PER_SPLIT).as_bytes(), path).unwrap();
        assert_eq!(
            ok.splits[0].shard_lengths.len() as u64,
            MAX_SHARDS_PER_SPLIT
        );
        let err = DatasetInfo::from_json(info(1 << 50).as_bytes(), path).unwrap_err();
        assert_eq!(
            err.to_string(),
            format!(
                "/d/dataset_info.json: split train: numShards {} is more than {MAX_SHARDS_PER_SPLIT}",
                1u64 << 50
            )
        );
    }

    #[test]
    fn bad_features_json_names_file_and_problem() {
        let err = FeaturesSpec::from_json(b"{not json", Path::new("/d/features.json")).unwrap_err();
        assert!(
            err.to_string()
                .starts_with("/d/features.json: malformed JSON"),
            "{err}"
        );
        let err = FeaturesSpec::from_json(
            br#"{"featuresDict":{"features":{"a":{"tensor":{"dtype":"complex64"}}}}}"#,
            Path::new("f.json"),
        )
        .unwrap_err();
        assert!(
            err.to_string().contains("a: unknown dtype \"complex64\""),
            "{err}"
        );
        let err = FeaturesSpec::from_json(br#"{"type":"x","content":{}}"#, Path::new("f.json"))
            .unwrap_err();
        assert!(err.to_string().contains("legacy"), "{err}");
        // Dimensions no record can hold are refused when the file is read, not divided by or
        // multiplied out later (found by tests/hostile_bytes.rs: a 0 panicked on a remainder).
        for (dims, want) in [
            (r#"["7", "0"]"#, "a: dimension 0"),
            (
                r#"["99999999999999", "99999999999999"]"#,
                "holds more values per step than can be addressed",
            ),
        ] {
            let json = format!(
                r#"{{"featuresDict":{{"features":{{"a":{{"tensor":{{"shape":{{"dimensions":{dims}}},"dtype":"float32","encoding":"none"}}}}}}}}}}"#
            );
            let err = FeaturesSpec::from_json(json.as_bytes(), Path::new("f.json")).unwrap_err();
            assert!(err.to_string().contains(want), "{dims}: {err}");
        }
    }
}

/// An error writing a TFDS version folder, naming the file.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {source}")]
pub struct WriteError {
    pub path: PathBuf,
    pub source: std::io::Error,
}

/// A `FeaturesDict` node of `features.json` holding `features` (a JSON object of nodes).
pub fn features_dict(features: Value) -> Value {
    serde_json::json!({
        "pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
        "featuresDict": {"features": features},
    })
}

/// Writes a TFDS version folder as TFDS lays it out: `train` shards named by
/// [`DEFAULT_FILEPATH_TEMPLATE`], then `features.json` and a `dataset_info.json` whose
/// `shardLengths` and `numBytes` (serialized sizes without framing) match what was written.
/// Shards are written one at a time, so a large set never sits in memory.
pub struct VersionDirWriter {
    dir: PathBuf,
    name: String,
    shards: usize,
    shard_lengths: Vec<u64>,
    num_bytes: u64,
}

const WRITE_BUFFER_BYTES: usize = 1 << 20;

impl VersionDirWriter {
    /// Creates `dir` for dataset `name` with `shards` train shards.
    pub fn create(dir: &Path, name: &str, shards: usize) -> Result<Self, WriteError> {
        std::fs::create_dir_all(dir).map_err(|source| WriteError {
            path: dir.to_path_buf(),
            source,
        })?;
        Ok(VersionDirWriter {
            dir: dir.to_path_buf(),
            name: name.to_string(),
            shards,
            shard_lengths: Vec::new(),
            num_bytes: 0,
        })
    }

    /// Writes the next shard's records; returns its path.
    pub fn write_shard<R: AsRef<[u8]>>(
        &mut self,
        records: impl IntoIterator<Item = R>,
    ) -> Result<PathBuf, WriteError> {
        let i = self.shard_lengths.len();
        let path = self.dir.join(format!(
            "{}-train.tfrecord-{i:05}-of-{:05}",
            self.name, self.shards
        ));
        let err = |source| WriteError {
            path: path.clone(),
            source,
        };
        let file = std::fs::File::create(&path).map_err(err)?;
        let mut w = super::tfrecord::RecordWriter::new(std::io::BufWriter::with_capacity(
            WRITE_BUFFER_BYTES,
            file,
        ));
        let mut n = 0;
        for r in records {
            self.num_bytes += r.as_ref().len() as u64;
            w.write_record(r.as_ref()).map_err(err)?;
            n += 1;
        }
        w.into_inner().map_err(err)?;
        self.shard_lengths.push(n);
        Ok(path)
    }

    /// Writes `features.json` and `dataset_info.json` (`module` and `release_note` describe the
    /// writer).
    pub fn finish(
        self,
        features: &Value,
        module: &str,
        release_note: &str,
    ) -> Result<(), WriteError> {
        let info = serde_json::json!({
            "fileFormat": "tfrecord",
            "moduleName": module,
            "name": self.name,
            "releaseNotes": {"1.0.0": release_note},
            "splits": [{
                "filepathTemplate": DEFAULT_FILEPATH_TEMPLATE,
                "name": "train",
                "numBytes": self.num_bytes.to_string(),
                "shardLengths": self.shard_lengths.iter().map(u64::to_string).collect::<Vec<_>>(),
            }],
            "version": "1.0.0",
        });
        for (file, v) in [("features.json", features), ("dataset_info.json", &info)] {
            let p = self.dir.join(file);
            std::fs::write(
                &p,
                serde_json::to_vec_pretty(v).expect("JSON values serialize"),
            )
            .map_err(|source| WriteError {
                path: p.clone(),
                source,
            })?;
        }
        Ok(())
    }
}
