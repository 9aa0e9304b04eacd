//! RLDS episodes (one `tf.train.Example` per episode, as TFDS writes them) decoded into
//! flowret's canonical frame and episode rows, driven by `features.json`.
//!
//! Decoding is two-phase: an episode is first checked whole (every step field present with
//! the same number of steps, list kinds and sizes as declared, strings UTF-8, integers in
//! range, canonical vectors finite) and only then appended, so a bad episode never leaves a
//! partial row behind and the episodes around it are kept.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BinaryBuilder, BooleanBuilder, FixedSizeListArray, Float32Builder,
    Float64Builder, Int64Builder, StringBuilder, StructArray, UInt32Builder, UInt64Builder,
};
use arrow::buffer::NullBuffer;
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use arrow::record_batch::RecordBatch;
use bytes::Bytes;
use sha2::{Digest, Sha256};

use super::example::{Example, FeatureKind};
use super::image;
use super::mapping::{Mapping, MappingError, VectorSource};
use super::tfds::{
    DatasetInfo, Dtype, Encoding, FeatureSpec, FeatureType, FeaturesSpec, Level, MetadataError,
};
use crate::schema;

/// Errors opening an RLDS dataset directory.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    Metadata(#[from] MetadataError),
    #[error("{dir}: {source}")]
    Mapping { dir: PathBuf, source: MappingError },
    #[error("{dir}: {what}")]
    Layout { dir: PathBuf, what: String },
}

/// Why one episode (record) could not be decoded. The caller adds file and offset.
#[derive(Debug, Clone, thiserror::Error)]
pub enum EpisodeError {
    #[error("not a tf.train.Example: {0}")]
    Protobuf(String),
    #[error("key {key}: {problem}")]
    Field { key: String, problem: String },
    #[error("step fields disagree on the number of steps: {key} has {found}, {reference_key} has {expected}")]
    StepCount {
        key: String,
        found: usize,
        reference_key: String,
        expected: usize,
    },
}

impl EpisodeError {
    /// The feature key the error concerns, if one.
    pub fn key(&self) -> Option<&str> {
        match self {
            EpisodeError::Protobuf(_) => None,
            EpisodeError::Field { key, .. } | EpisodeError::StepCount { key, .. } => Some(key),
        }
    }
}

fn field_err(key: &str, problem: impl Into<String>) -> EpisodeError {
    EpisodeError::Field {
        key: key.to_string(),
        problem: problem.into(),
    }
}

/// A camera column and the source key it comes from.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Camera {
    pub column: String,
    pub key: String,
}

/// An RLDS dataset version directory: its metadata, mapping and the Arrow schemas of the rows
/// it produces.
#[derive(Debug, Clone)]
pub struct RldsDataset {
    pub dir: PathBuf,
    pub info: DatasetInfo,
    pub spec: FeaturesSpec,
    /// sha256 of `features.json`, part of every unit's fingerprint.
    pub features_sha256: String,
    pub mapping: Mapping,
    pub layout: Arc<FrameLayout>,
}

impl RldsDataset {
    /// Opens `<dir>/{dataset_info.json, features.json}` and fits the mapping (`None` picks one
    /// from the dataset's name).
    pub fn open(dir: &Path, mapping: Option<&str>) -> Result<Self, DatasetError> {
        let info = DatasetInfo::from_file(&dir.join("dataset_info.json"))?;
        let features_path = dir.join("features.json");
        let text = std::fs::read(&features_path).map_err(|source| MetadataError::Read {
            path: features_path.clone(),
            source,
        })?;
        Self::from_metadata(dir, info, &text, mapping)
    }

    /// As [`RldsDataset::open`], from the parsed `dataset_info.json` and the text of
    /// `features.json` of the folder `dir` (which errors name).
    pub fn from_metadata(
        dir: &Path,
        info: DatasetInfo,
        features_text: &[u8],
        mapping: Option<&str>,
    ) -> Result<Self, DatasetError> {
        let features_path = dir.join("features.json");
        let spec = FeaturesSpec::from_json(features_text, &features_path)?;
        let features_sha256 = hex::encode(Sha256::digest(features_text));
        let name = mapping.unwrap_or_else(|| Mapping::detect(&info.name));
        let mapping = Mapping::build(name, &spec).map_err(|source| DatasetError::Mapping {
            dir: dir.to_path_buf(),
            source,
        })?;
        let layout = FrameLayout::new(&spec, &mapping).map_err(|what| DatasetError::Layout {
            dir: dir.to_path_buf(),
            what,
        })?;
        Ok(RldsDataset {
            dir: dir.to_path_buf(),
            info,
            spec,
            features_sha256,
            mapping,
            layout: Arc::new(layout),
        })
    }
}

/// A source field kept under its own key.
#[derive(Debug, Clone)]
struct SourceColumn {
    /// Column name: the TFDS key, or `source/<key>` where the key equals a canonical column.
    name: String,
    spec: FeatureSpec,
    /// Element type stored (the on-disk type: float32 for `encoding: none` floats).
    element: DataType,
    /// `Some(n)` when stored as `FixedSizeList<element, n>`.
    width: Option<usize>,
}

/// The column plan for one dataset: which columns frames and episodes files have, and where
/// each comes from.
#[derive(Debug)]
pub struct FrameLayout {
    pub frames_schema: SchemaRef,
    pub episodes_schema: SchemaRef,
    pub cameras: Vec<Camera>,
    mapping: Mapping,
    step_columns: Vec<SourceColumn>,
    episode_columns: Vec<SourceColumn>,
    /// Step-level keys, all of which must agree on the number of steps.
    step_keys: Vec<FeatureSpec>,
}

/// Prefix of a source column whose key equals a canonical column's name.
pub const SOURCE_PREFIX: &str = "source/";

/// Names of canonical columns, which camera columns may not take.
const CANONICAL_NAMES: &[&str] = &[
    "split",
    "episode_id",
    "step",
    "episode_len",
    "is_first",
    "is_last",
    "is_terminal",
    "reward",
    "discount",
    "language",
    "state",
    "action",
    "ee_pos",
    "dataset",
];

fn element_type(spec: &FeatureSpec) -> (DataType, Option<usize>) {
    match &spec.ty {
        FeatureType::Text => (DataType::Utf8, None),
        FeatureType::Image { .. } => (schema::image_type(), None),
        FeatureType::Tensor {
            dtype,
            shape,
            encoding,
        } => {
            let elem = match (dtype, encoding) {
                (Dtype::Bool, _) => DataType::Boolean,
                (Dtype::String, _) => DataType::Utf8,
                // TFDS writes every float as float32 when not byte-encoded (formats.md §1.3).
                (d, Encoding::None) if d.is_float() => DataType::Float32,
                (Dtype::Float16 | Dtype::Float32, _) => DataType::Float32,
                (Dtype::Float64, _) => DataType::Float64,
                (Dtype::Int8, _) => DataType::Int8,
                (Dtype::Int16, _) => DataType::Int16,
                (Dtype::Int32, _) => DataType::Int32,
                (Dtype::Int64, _) => DataType::Int64,
                (Dtype::Uint8, _) => DataType::UInt8,
                (Dtype::Uint16, _) => DataType::UInt16,
                (Dtype::Uint32, _) => DataType::UInt32,
                (Dtype::Uint64, _) => DataType::UInt64,
            };
            let n: usize = shape.iter().map(|d| d.unwrap_or(1)).product();
            (elem, (!shape.is_empty()).then_some(n))
        }
    }
}

fn source_field(col: &SourceColumn, nullable: bool) -> Field {
    let ty = match col.width {
        Some(n) => DataType::FixedSizeList(
            Arc::new(Field::new_list_field(col.element.clone(), true)),
            n as i32,
        ),
        None => col.element.clone(),
    };
    let mut md = HashMap::from([(schema::META_SOURCE_KEY.to_string(), col.spec.key.clone())]);
    if let FeatureType::Tensor { dtype, shape, .. } = &col.spec.ty {
        md.insert(
            schema::META_SOURCE_DTYPE.into(),
            serde_json::to_string(dtype)
                .unwrap_or_default()
                .trim_matches('"')
                .into(),
        );
        if shape.len() > 1 {
            md.insert(
                schema::META_SHAPE.into(),
                serde_json::to_string(shape).unwrap_or_default(),
            );
        }
    }
    if let Some(d) = &col.spec.description {
        md.insert("description".into(), d.clone());
    }
    Field::new(col.name.clone(), ty, nullable).with_metadata(md)
}

impl FrameLayout {
    fn new(spec: &FeaturesSpec, mapping: &Mapping) -> Result<Self, String> {
        let consumed = mapping.consumed_keys(spec);
        let mut frames = schema::frame_key_fields();
        for (name, v) in [
            ("state", &mapping.state),
            ("action", &mapping.action),
            ("ee_pos", &mapping.ee_pos),
        ] {
            if let Some(v) = v {
                frames.push(Field::new(name, schema::vector_type(v.width()), false));
            }
        }
        let mut cameras = Vec::new();
        let mut step_columns = Vec::new();
        let mut episode_columns = Vec::new();
        let mut step_keys = Vec::new();
        for f in &spec.features {
            if f.level == Level::Step {
                step_keys.push(f.clone());
            }
            if consumed.contains(&f.key) {
                continue;
            }
            if let (FeatureType::Image { .. }, Level::Step) = (&f.ty, f.level) {
                let leaf = f.key.rsplit('/').next().unwrap_or(&f.key);
                let clash = CANONICAL_NAMES.contains(&leaf)
                    || cameras.iter().any(|c: &Camera| c.column == leaf);
                let column = if clash {
                    f.key.clone()
                } else {
                    leaf.to_string()
                };
                cameras.push(Camera {
                    column,
                    key: f.key.clone(),
                });
                continue;
            }
            let (element, width) = element_type(f);
            let canonical = match f.level {
                Level::Step => CANONICAL_NAMES.contains(&f.key.as_str()),
                Level::Episode => {
                    f.key == "dataset"
                        || schema::episode_key_fields()
                            .iter()
                            .any(|k| k.name() == &f.key)
                }
            };
            let name = if canonical {
                format!("{SOURCE_PREFIX}{}", f.key)
            } else {
                f.key.clone()
            };
            let col = SourceColumn {
                name,
                spec: f.clone(),
                element,
                width,
            };
            match f.level {
                Level::Step => step_columns.push(col),
                Level::Episode => episode_columns.push(col),
            }
        }
        for c in &cameras {
            frames.push(
                Field::new(c.column.clone(), schema::image_type(), false).with_metadata(
                    HashMap::from([(schema::META_SOURCE_KEY.to_string(), c.key.clone())]),
                ),
            );
        }
        frames.extend(step_columns.iter().map(|c| source_field(c, false)));
        let mut episodes = schema::episode_key_fields();
        episodes.extend(episode_columns.iter().map(|c| source_field(c, true)));
        let mut table_md = schema::table_metadata("frames");
        table_md.insert(
            "flowret.mapping".into(),
            serde_json::to_string(mapping).map_err(|e| e.to_string())?,
        );
        table_md.insert(
            "flowret.cameras".into(),
            serde_json::to_string(&cameras).map_err(|e| e.to_string())?,
        );
        let frames_schema = Arc::new(Schema::new_with_metadata(frames, table_md));
        let episodes_schema = Arc::new(Schema::new_with_metadata(
            episodes,
            schema::table_metadata("episodes"),
        ));
        Ok(FrameLayout {
            frames_schema,
            episodes_schema,
            cameras,
            mapping: mapping.clone(),
            step_columns,
            episode_columns,
            step_keys,
        })
    }
}

/// Where an episode came from: its split, its stable id and its place in the source.
#[derive(Debug, Clone)]
pub struct EpisodeOrigin<'a> {
    pub split: &'a str,
    pub source_file: &'a str,
    pub record: u64,
    pub offset: u64,
}

impl EpisodeOrigin<'_> {
    /// The stable episode id: source file name and record index, never processing order.
    pub fn episode_id(&self) -> String {
        format!("{}#{}", self.source_file, self.record)
    }
}

/// Values of one numeric field after decoding, borrowed from the Example where possible.
enum Values<'a> {
    F32(&'a [f32]),
    I64(&'a [i64]),
    Bytes(&'a [Bytes]),
    /// Decoded from a bytes/zlib-encoded tensor.
    Decoded(Decoded),
}

enum Decoded {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    U64(Vec<u64>),
    Bool(Vec<bool>),
}

fn list_of<'a>(
    features: &'a HashMap<String, super::example::Feature>,
    key: &str,
) -> Option<&'a FeatureKind> {
    features.get(key).and_then(|f| f.kind.as_ref())
}

fn expected_list(spec: &FeatureSpec) -> &'static str {
    match &spec.ty {
        FeatureType::Text | FeatureType::Image { .. } => "bytes_list",
        FeatureType::Tensor {
            encoding: Encoding::Bytes | Encoding::Zlib,
            ..
        } => "bytes_list",
        FeatureType::Tensor {
            dtype: Dtype::String,
            ..
        } => "bytes_list",
        FeatureType::Tensor { dtype, .. } if dtype.is_float() => "float_list",
        FeatureType::Tensor { .. } => "int64_list",
    }
}

fn int_range(dtype: Dtype) -> Option<(i64, i64)> {
    Some(match dtype {
        Dtype::Int8 => (i8::MIN as i64, i8::MAX as i64),
        Dtype::Int16 => (i16::MIN as i64, i16::MAX as i64),
        Dtype::Int32 => (i32::MIN as i64, i32::MAX as i64),
        Dtype::Uint8 => (0, u8::MAX as i64),
        Dtype::Uint16 => (0, u16::MAX as i64),
        Dtype::Uint32 => (0, u32::MAX as i64),
        _ => return None,
    })
}

fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let frac = (h & 0x3ff) as u32;
    let bits = match (exp, frac) {
        (0, 0) => sign,
        (0, f) => {
            // Subnormal: renormalise.
            let shift = f.leading_zeros() - 21;
            sign | ((113 - shift) << 23) | (((f << shift) & 0x3ff) << 13)
        }
        (0x1f, f) => sign | 0x7f80_0000 | (f << 13),
        (e, f) => sign | ((e + 112) << 23) | (f << 13),
    };
    f32::from_bits(bits)
}

/// Decodes one `ndarray.tobytes()` blob (little-endian) of `dtype`.
fn decode_tensor_bytes(
    key: &str,
    dtype: Dtype,
    raw: &[u8],
    out: &mut Decoded,
) -> Result<(), EpisodeError> {
    let width = dtype
        .byte_width()
        .ok_or_else(|| field_err(key, "string tensors cannot be byte-encoded"))?;
    if !raw.len().is_multiple_of(width) {
        return Err(field_err(
            key,
            format!(
                "{} bytes is not a whole number of {width}-byte elements",
                raw.len()
            ),
        ));
    }
    let chunks = raw.chunks_exact(width);
    match (dtype, out) {
        (Dtype::Float32, Decoded::F32(v)) => {
            v.extend(chunks.map(|c| f32::from_le_bytes(c.try_into().expect("4"))))
        }
        (Dtype::Float16, Decoded::F32(v)) => {
            v.extend(chunks.map(|c| f16_to_f32(u16::from_le_bytes(c.try_into().expect("2")))))
        }
        (Dtype::Float64, Decoded::F64(v)) => {
            v.extend(chunks.map(|c| f64::from_le_bytes(c.try_into().expect("8"))))
        }
        (Dtype::Bool, Decoded::Bool(v)) => v.extend(raw.iter().map(|b| *b != 0)),
        (Dtype::Uint64, Decoded::U64(v)) => {
            v.extend(chunks.map(|c| u64::from_le_bytes(c.try_into().expect("8"))))
        }
        (_, Decoded::I64(v)) => v.extend(chunks.map(|c| match dtype {
            Dtype::Int8 => c[0] as i8 as i64,
            Dtype::Uint8 => c[0] as i64,
            Dtype::Int16 => i16::from_le_bytes(c.try_into().expect("2")) as i64,
            Dtype::Uint16 => u16::from_le_bytes(c.try_into().expect("2")) as i64,
            Dtype::Int32 => i32::from_le_bytes(c.try_into().expect("4")) as i64,
            Dtype::Uint32 => u32::from_le_bytes(c.try_into().expect("4")) as i64,
            _ => i64::from_le_bytes(c.try_into().expect("8")),
        })),
        _ => {
            return Err(field_err(
                key,
                "internal: decoded buffer does not match dtype",
            ))
        }
    }
    Ok(())
}

fn decoded_for(dtype: Dtype) -> Decoded {
    match dtype {
        Dtype::Float16 | Dtype::Float32 => Decoded::F32(Vec::new()),
        Dtype::Float64 => Decoded::F64(Vec::new()),
        Dtype::Bool => Decoded::Bool(Vec::new()),
        Dtype::Uint64 => Decoded::U64(Vec::new()),
        _ => Decoded::I64(Vec::new()),
    }
}

fn decoded_len(d: &Decoded) -> usize {
    match d {
        Decoded::F32(v) => v.len(),
        Decoded::F64(v) => v.len(),
        Decoded::I64(v) => v.len(),
        Decoded::U64(v) => v.len(),
        Decoded::Bool(v) => v.len(),
    }
}

/// Checks one field's list against its spec and returns its values and item count (steps for
/// step fields, 1 for episode fields).
fn check_field<'a>(
    spec: &FeatureSpec,
    list: Option<&'a FeatureKind>,
) -> Result<(Values<'a>, usize), EpisodeError> {
    let key = spec.key.as_str();
    let per_item = spec
        .entries_per_item()
        .filter(|&n| n > 0)
        .ok_or_else(|| field_err(key, "dynamic or empty shape"))?;
    let expected = expected_list(spec);
    let empty = (Values::F32(&[]), 0);
    let Some(list) = list else { return Ok(empty) };
    if list.is_empty() {
        return Ok(empty);
    }
    if list.name() != expected {
        return Err(field_err(
            key,
            format!(
                "features.json declares {expected}, the record holds {}",
                list.name()
            ),
        ));
    }
    if list.len() % per_item != 0 {
        return Err(field_err(
            key,
            format!(
                "{} values is not a whole number of items of {per_item} values each",
                list.len()
            ),
        ));
    }
    let items = list.len() / per_item;
    let values = match list {
        FeatureKind::FloatList(l) => Values::F32(&l.value),
        FeatureKind::Int64List(l) => {
            if let FeatureType::Tensor { dtype, .. } = &spec.ty {
                if let Some((lo, hi)) = int_range(*dtype) {
                    if let Some(bad) = l.value.iter().find(|v| **v < lo || **v > hi) {
                        return Err(field_err(
                            key,
                            format!("value {bad} is out of range for {dtype:?}"),
                        ));
                    }
                }
            }
            Values::I64(&l.value)
        }
        FeatureKind::BytesList(l) => match &spec.ty {
            FeatureType::Tensor {
                dtype,
                shape,
                encoding: enc @ (Encoding::Bytes | Encoding::Zlib),
            } => {
                let mut out = decoded_for(*dtype);
                let n: Option<usize> = shape.iter().try_fold(1usize, |a, d| d.map(|d| a * d));
                for (i, blob) in l.value.iter().enumerate() {
                    let raw: std::borrow::Cow<[u8]> = if *enc == Encoding::Zlib {
                        let mut buf = Vec::new();
                        flate2::read::ZlibDecoder::new(&blob[..])
                            .read_to_end(&mut buf)
                            .map_err(|e| field_err(key, format!("item {i}: bad zlib data: {e}")))?;
                        buf.into()
                    } else {
                        (&blob[..]).into()
                    };
                    let before = decoded_len(&out);
                    decode_tensor_bytes(key, *dtype, &raw, &mut out)?;
                    let got = decoded_len(&out) - before;
                    match n {
                        Some(n) if got != n => {
                            return Err(field_err(
                                key,
                                format!("item {i}: {got} elements, shape {shape:?} needs {n}"),
                            ))
                        }
                        None => {
                            return Err(field_err(
                                key,
                                "byte-encoded tensors with dynamic shapes are not supported",
                            ))
                        }
                        _ => {}
                    }
                }
                Values::Decoded(out)
            }
            FeatureType::Text | FeatureType::Tensor { .. } => {
                if let Some(i) = l.value.iter().position(|b| std::str::from_utf8(b).is_err()) {
                    return Err(field_err(key, format!("item {i} is not valid UTF-8")));
                }
                Values::Bytes(&l.value)
            }
            FeatureType::Image { .. } => Values::Bytes(&l.value),
        },
    };
    Ok((values, items))
}

/// One column being filled.
enum ColumnBuilder {
    Bool(BooleanBuilder),
    F32(Float32Builder),
    F64(Float64Builder),
    I64(Int64Builder),
    U64(UInt64Builder),
    Str(StringBuilder),
    Image {
        bytes: BinaryBuilder,
        format: StringBuilder,
        height: UInt32Builder,
        width: UInt32Builder,
    },
}

struct Column {
    field: Arc<Field>,
    builder: ColumnBuilder,
    element: DataType,
    width: Option<usize>,
    /// Row validity for list columns (scalar builders track their own).
    list_valid: Vec<bool>,
}

/// Bytes reserved up front for each image column of a batch: the row-group target plus
/// headroom for the episode that crosses it, so the builder never reallocates (and copies)
/// while a batch fills. Untouched pages of the reservation cost no memory.
const IMAGE_BUFFER_RESERVE: usize = 2 * crate::store::parquet::ROW_GROUP_TARGET_BYTES;

impl Column {
    fn new(field: Field, element: DataType, width: Option<usize>) -> Self {
        let builder = match &element {
            DataType::Boolean => ColumnBuilder::Bool(BooleanBuilder::new()),
            DataType::Float32 => ColumnBuilder::F32(Float32Builder::new()),
            DataType::Float64 => ColumnBuilder::F64(Float64Builder::new()),
            DataType::UInt64 => ColumnBuilder::U64(UInt64Builder::new()),
            DataType::Utf8 => ColumnBuilder::Str(StringBuilder::new()),
            DataType::Struct(_) => ColumnBuilder::Image {
                bytes: BinaryBuilder::with_capacity(1024, IMAGE_BUFFER_RESERVE),
                format: StringBuilder::new(),
                height: UInt32Builder::new(),
                width: UInt32Builder::new(),
            },
            _ => ColumnBuilder::I64(Int64Builder::new()),
        };
        Column {
            field: Arc::new(field),
            builder,
            element,
            width,
            list_valid: Vec::new(),
        }
    }

    fn source(col: &SourceColumn, nullable: bool) -> Self {
        Column::new(source_field(col, nullable), col.element.clone(), col.width)
    }

    /// Appends items `[from, from + count)` of `values`, `per_item` values each.
    fn append(&mut self, values: &Values, from: usize, count: usize, per_item: usize) {
        let (lo, hi) = (from * per_item, (from + count) * per_item);
        match (&mut self.builder, values) {
            (ColumnBuilder::F32(b), Values::F32(v)) => b.append_slice(&v[lo..hi]),
            (ColumnBuilder::Bool(b), Values::I64(v)) => {
                v[lo..hi].iter().for_each(|x| b.append_value(*x != 0))
            }
            (ColumnBuilder::U64(b), Values::I64(v)) => {
                v[lo..hi].iter().for_each(|x| b.append_value(*x as u64))
            }
            (ColumnBuilder::I64(b), Values::I64(v)) => b.append_slice(&v[lo..hi]),
            (ColumnBuilder::Str(b), Values::Bytes(v)) => {
                // Checked to be UTF-8 in `check_field`.
                v[lo..hi]
                    .iter()
                    .for_each(|s| b.append_value(std::str::from_utf8(s).unwrap_or_default()))
            }
            (
                ColumnBuilder::Image {
                    bytes,
                    format,
                    height,
                    width,
                },
                Values::Bytes(v),
            ) => {
                for img in &v[lo..hi] {
                    let header = image::sniff(img);
                    bytes.append_value(img);
                    format.append_value(header.format.as_str());
                    height.append_option(header.size.map(|s| s.0));
                    width.append_option(header.size.map(|s| s.1));
                }
            }
            (ColumnBuilder::F32(b), Values::Decoded(Decoded::F32(v))) => b.append_slice(&v[lo..hi]),
            (ColumnBuilder::F64(b), Values::Decoded(Decoded::F64(v))) => b.append_slice(&v[lo..hi]),
            (ColumnBuilder::I64(b), Values::Decoded(Decoded::I64(v))) => b.append_slice(&v[lo..hi]),
            (ColumnBuilder::U64(b), Values::Decoded(Decoded::U64(v))) => b.append_slice(&v[lo..hi]),
            (ColumnBuilder::Bool(b), Values::Decoded(Decoded::Bool(v))) => {
                b.append_slice(&v[lo..hi])
            }
            // An absent episode field: nulls.
            (_, _) => {
                self.append_nulls(count);
                return;
            }
        }
        if self.width.is_some() {
            self.list_valid.extend(std::iter::repeat_n(true, count));
        }
    }

    fn append_nulls(&mut self, count: usize) {
        let n = count * self.width.unwrap_or(1);
        match &mut self.builder {
            ColumnBuilder::Bool(b) => b.append_nulls(n),
            ColumnBuilder::F32(b) => b.append_nulls(n),
            ColumnBuilder::F64(b) => b.append_nulls(n),
            ColumnBuilder::I64(b) => b.append_nulls(n),
            ColumnBuilder::U64(b) => b.append_nulls(n),
            ColumnBuilder::Str(b) => (0..n).for_each(|_| b.append_null()),
            ColumnBuilder::Image {
                bytes,
                format,
                height,
                width,
            } => (0..n).for_each(|_| {
                bytes.append_value([]);
                format.append_value(image::ImageFormat::Unknown.as_str());
                height.append_null();
                width.append_null();
            }),
        }
        if self.width.is_some() {
            self.list_valid.extend(std::iter::repeat_n(false, count));
        }
    }

    fn finish(&mut self) -> ArrayRef {
        let values: ArrayRef = match &mut self.builder {
            ColumnBuilder::Bool(b) => Arc::new(b.finish()),
            ColumnBuilder::F32(b) => Arc::new(b.finish()),
            ColumnBuilder::F64(b) => Arc::new(b.finish()),
            ColumnBuilder::I64(b) => Arc::new(b.finish()),
            ColumnBuilder::U64(b) => Arc::new(b.finish()),
            ColumnBuilder::Str(b) => Arc::new(b.finish()),
            ColumnBuilder::Image {
                bytes,
                format,
                height,
                width,
            } => Arc::new(StructArray::new(
                schema::image_fields(),
                vec![
                    Arc::new(bytes.finish()),
                    Arc::new(format.finish()),
                    Arc::new(height.finish()),
                    Arc::new(width.finish()),
                ],
                None,
            )),
        };
        // Integers were range-checked, so this cast is exact.
        let values = if values.data_type() != &self.element {
            arrow::compute::cast(&values, &self.element).expect("range-checked integer cast")
        } else {
            values
        };
        match self.width {
            None => values,
            Some(n) => {
                let nulls = std::mem::take(&mut self.list_valid);
                let nulls = nulls.iter().any(|v| !v).then(|| NullBuffer::from(nulls));
                let item = Arc::new(Field::new_list_field(self.element.clone(), true));
                Arc::new(FixedSizeListArray::new(item, n as i32, values, nulls))
            }
        }
    }
}

/// Accumulates decoded episodes into frames and episodes record batches.
pub struct BatchBuilder {
    layout: Arc<FrameLayout>,
    frame_columns: Vec<Column>,
    episode_columns: Vec<Column>,
    frame_rows: usize,
    episode_rows: usize,
    approx_bytes: usize,
}

/// Widths of the canonical vector columns, in schema order after the key columns.
fn vector_sources(m: &Mapping) -> Vec<&VectorSource> {
    [&m.state, &m.action, &m.ee_pos]
        .into_iter()
        .flatten()
        .collect()
}

impl BatchBuilder {
    /// An empty builder for one dataset's layout.
    pub fn new(layout: Arc<FrameLayout>) -> Self {
        let mut b = BatchBuilder {
            layout,
            frame_columns: Vec::new(),
            episode_columns: Vec::new(),
            frame_rows: 0,
            episode_rows: 0,
            approx_bytes: 0,
        };
        b.reset();
        b
    }

    fn reset(&mut self) {
        let l = &self.layout;
        self.frame_columns = l
            .frames_schema
            .fields()
            .iter()
            .map(|f| {
                let (element, width) = match f.data_type() {
                    DataType::FixedSizeList(item, n) => {
                        (item.data_type().clone(), Some(*n as usize))
                    }
                    other => (other.clone(), None),
                };
                Column::new(f.as_ref().clone(), element, width)
            })
            .collect();
        let n_key = schema::episode_key_fields().len();
        self.episode_columns = l.episodes_schema.fields()[..n_key]
            .iter()
            .map(|f| Column::new(f.as_ref().clone(), f.data_type().clone(), None))
            .chain(l.episode_columns.iter().map(|c| Column::source(c, true)))
            .collect();
        self.frame_rows = 0;
        self.episode_rows = 0;
        self.approx_bytes = 0;
    }

    /// Frame rows buffered.
    pub fn frame_rows(&self) -> usize {
        self.frame_rows
    }

    /// Approximate bytes buffered (the encoded size of the episodes added).
    pub fn approx_bytes(&self) -> usize {
        self.approx_bytes
    }

    /// Checks one episode whole and, only if it is sound, appends its rows. Returns the number
    /// of steps appended.
    pub fn push_episode(
        &mut self,
        example: &Example,
        origin: &EpisodeOrigin,
        encoded_len: usize,
    ) -> Result<usize, EpisodeError> {
        let layout = Arc::clone(&self.layout);
        let empty = HashMap::new();
        let features = example
            .features
            .as_ref()
            .map(|f| &f.feature)
            .unwrap_or(&empty);

        // Phase 1: check every step field and agree on T.
        let mut checked: HashMap<&str, (Values, usize)> = HashMap::new();
        for spec in &layout.step_keys {
            let (values, items) = check_field(spec, list_of(features, &spec.key))?;
            checked.insert(&spec.key, (values, items));
        }
        // The step count most fields agree on; the first field (in key order) that disagrees
        // with it is the one reported, beside a field that agrees.
        let mut votes: Vec<(usize, usize)> = Vec::new();
        for spec in &layout.step_keys {
            let n = checked[spec.key.as_str()].1;
            match votes.iter_mut().find(|(t, _)| *t == n) {
                Some((_, c)) => *c += 1,
                None => votes.push((n, 1)),
            }
        }
        let steps = votes
            .iter()
            .max_by_key(|(t, c)| (*c, *t))
            .map(|(t, _)| *t)
            .unwrap_or(0);
        if votes.len() > 1 {
            let agree = layout
                .step_keys
                .iter()
                .find(|s| checked[s.key.as_str()].1 == steps);
            let odd = layout
                .step_keys
                .iter()
                .find(|s| checked[s.key.as_str()].1 != steps);
            if let (Some(agree), Some(odd)) = (agree, odd) {
                return Err(EpisodeError::StepCount {
                    key: odd.key.clone(),
                    found: checked[odd.key.as_str()].1,
                    reference_key: agree.key.clone(),
                    expected: steps,
                });
            }
        }
        let mut episode_values: Vec<(Values, usize)> = Vec::new();
        for col in &layout.episode_columns {
            let (v, n) = check_field(&col.spec, list_of(features, &col.spec.key))?;
            if n > 1 {
                return Err(field_err(
                    &col.spec.key,
                    format!("episode field holds {n} items, expected 1"),
                ));
            }
            episode_values.push((v, n));
        }
        // Canonical vectors: assemble and check finiteness before anything is appended.
        let mapping = &layout.mapping;
        let mut vectors: Vec<Vec<f32>> = Vec::new();
        for v in vector_sources(mapping) {
            let width = v.width();
            let mut out = Vec::with_capacity(width * steps);
            for t in 0..steps {
                for (key, range) in &v.parts {
                    let per = layout
                        .step_keys
                        .iter()
                        .find(|s| &s.key == key)
                        .and_then(|s| s.entries_per_item())
                        .unwrap_or(0);
                    match checked.get(key.as_str()) {
                        Some((Values::F32(vals), _)) if !vals.is_empty() => {
                            out.extend_from_slice(&vals[t * per + range.start..t * per + range.end])
                        }
                        _ => return Err(field_err(key, "missing, but the mapping needs it")),
                    }
                }
            }
            if let Some(i) = out.iter().position(|x| !x.is_finite()) {
                let (key, _) = &v.parts[0];
                return Err(field_err(
                    key,
                    format!("non-finite value at step {}", i / width),
                ));
            }
            vectors.push(out);
        }

        // Phase 2: append.
        let id = origin.episode_id();
        let mut cols = self.frame_columns.iter_mut();
        let mut next = || cols.next().expect("column plan matches schema");
        let steps_u32 = steps as u32;
        let flag = |key: &Option<String>, derived: &dyn Fn(usize) -> bool| -> Vec<bool> {
            match key.as_ref().and_then(|k| checked.get(k.as_str())) {
                Some((Values::I64(v), _)) if !v.is_empty() => v.iter().map(|x| *x != 0).collect(),
                _ => (0..steps).map(derived).collect(),
            }
        };
        // split, episode_id, step, episode_len
        if let ColumnBuilder::Str(b) = &mut next().builder {
            (0..steps).for_each(|_| b.append_value(origin.split));
        }
        if let ColumnBuilder::Str(b) = &mut next().builder {
            (0..steps).for_each(|_| b.append_value(&id));
        }
        if let ColumnBuilder::I64(b) = &mut next().builder {
            (0..steps).for_each(|t| b.append_value(t as i64));
        }
        if let ColumnBuilder::I64(b) = &mut next().builder {
            (0..steps).for_each(|_| b.append_value(steps as i64));
        }
        let is_first = flag(&mapping.is_first, &|t| t == 0);
        let is_last = flag(&mapping.is_last, &|t| t + 1 == steps);
        let is_terminal = flag(&mapping.is_terminal, &|_| false);
        for flags in [is_first, is_last, is_terminal] {
            if let ColumnBuilder::Bool(b) = &mut next().builder {
                b.append_slice(&flags);
            }
        }
        for key in [&mapping.reward, &mapping.discount] {
            if let ColumnBuilder::F32(b) = &mut next().builder {
                match key.as_ref().and_then(|k| checked.get(k.as_str())) {
                    Some((Values::F32(v), _)) if !v.is_empty() => b.append_slice(v),
                    _ => b.append_nulls(steps),
                }
            }
        }
        let language: Option<&[Bytes]> = match mapping
            .language
            .as_ref()
            .and_then(|k| checked.get(k.as_str()))
        {
            Some((Values::Bytes(v), _)) if !v.is_empty() => Some(v),
            _ => None,
        };
        if let ColumnBuilder::Str(b) = &mut next().builder {
            match language {
                Some(v) => v
                    .iter()
                    .for_each(|s| b.append_value(std::str::from_utf8(s).unwrap_or_default())),
                None => (0..steps).for_each(|_| b.append_null()),
            }
        }
        for (v, vals) in vector_sources(mapping).into_iter().zip(&vectors) {
            let c = next();
            if let ColumnBuilder::F32(b) = &mut c.builder {
                b.append_slice(vals);
            }
            c.list_valid.extend(std::iter::repeat_n(true, steps));
            debug_assert_eq!(vals.len(), v.width() * steps);
        }
        for cam in &layout.cameras {
            let (values, _) = &checked[cam.key.as_str()];
            next().append(values, 0, steps, 1);
        }
        for col in &layout.step_columns {
            let (values, _) = &checked[col.spec.key.as_str()];
            let per = col.spec.entries_per_item().unwrap_or(1);
            let per = if matches!(values, Values::Decoded(_)) {
                col.width.unwrap_or(1)
            } else {
                per
            };
            next().append(values, 0, steps, per);
        }

        // The episode row.
        let mut ecols = self.episode_columns.iter_mut();
        let mut enext = || ecols.next().expect("episode column plan matches schema");
        let first_language = language
            .and_then(|v| v.iter().find(|s| !s.is_empty()))
            .map(|s| std::str::from_utf8(s).unwrap_or_default().to_string());
        if let ColumnBuilder::Str(b) = &mut enext().builder {
            b.append_value(origin.split);
        }
        if let ColumnBuilder::Str(b) = &mut enext().builder {
            b.append_value(&id);
        }
        if let ColumnBuilder::Str(b) = &mut enext().builder {
            b.append_value(origin.source_file);
        }
        if let ColumnBuilder::U64(b) = &mut enext().builder {
            b.append_value(origin.record);
        }
        if let ColumnBuilder::U64(b) = &mut enext().builder {
            b.append_value(origin.offset);
        }
        if let ColumnBuilder::I64(b) = &mut enext().builder {
            b.append_value(steps_u32 as i64);
        }
        if let ColumnBuilder::Str(b) = &mut enext().builder {
            b.append_option(first_language);
        }
        if let ColumnBuilder::Str(b) = &mut enext().builder {
            b.append_value(&mapping.name);
        }
        if let ColumnBuilder::F32(b) = &mut enext().builder {
            b.append_option(mapping.control_hz);
        }
        for (col, (values, n)) in layout.episode_columns.iter().zip(&episode_values) {
            let c = enext();
            if *n == 0 {
                c.append_nulls(1);
            } else {
                let per = if matches!(values, Values::Decoded(_)) {
                    col.width.unwrap_or(1)
                } else {
                    col.spec.entries_per_item().unwrap_or(1)
                };
                c.append(values, 0, 1, per);
            }
        }
        self.frame_rows += steps;
        self.episode_rows += 1;
        self.approx_bytes += encoded_len;
        Ok(steps)
    }

    /// Takes the buffered rows as (frames, episodes) batches and starts empty again.
    pub fn take(&mut self) -> (RecordBatch, RecordBatch) {
        let frames: Vec<ArrayRef> = self.frame_columns.iter_mut().map(Column::finish).collect();
        let episodes: Vec<ArrayRef> = self
            .episode_columns
            .iter_mut()
            .map(Column::finish)
            .collect();
        let fs = Arc::new(Schema::new_with_metadata(
            self.frame_columns
                .iter()
                .map(|c| c.field.clone())
                .collect::<Vec<_>>(),
            self.layout.frames_schema.metadata().clone(),
        ));
        let es = Arc::new(Schema::new_with_metadata(
            self.episode_columns
                .iter()
                .map(|c| c.field.clone())
                .collect::<Vec<_>>(),
            self.layout.episodes_schema.metadata().clone(),
        ));
        let frames =
            RecordBatch::try_new(fs, frames).expect("columns built to the layout's schema");
        let episodes =
            RecordBatch::try_new(es, episodes).expect("columns built to the layout's schema");
        self.reset();
        (frames, episodes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sources::example::{decode_example, ExampleBuilder};
    use arrow::array::AsArray;
    use std::io::Write;

    const FEATURES: &str = r#"{"featuresDict":{"features":{
        "steps":{"sequence":{"length":"-1","feature":{"featuresDict":{"features":{
            "action":{"tensor":{"shape":{"dimensions":["2"]},"dtype":"float32","encoding":"none"}},
            "depth":{"tensor":{"shape":{"dimensions":["2","2"]},"dtype":"float64","encoding":"zlib"}},
            "code":{"tensor":{"shape":{},"dtype":"int16","encoding":"bytes"}},
            "half":{"tensor":{"shape":{},"dtype":"float16","encoding":"bytes"}},
            "flag":{"tensor":{"shape":{},"dtype":"bool","encoding":"none"}},
            "big":{"tensor":{"shape":{},"dtype":"uint64","encoding":"none"}}}}}}},
        "episode_id":{"tensor":{"shape":{},"dtype":"int32","encoding":"none"}},
        "note":{"text":{}}}}}"#;

    fn zlib(b: &[u8]) -> Bytes {
        let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
        e.write_all(b).unwrap();
        Bytes::from(e.finish().unwrap())
    }

    fn layout() -> Arc<FrameLayout> {
        let spec =
            FeaturesSpec::from_json(FEATURES.as_bytes(), Path::new("features.json")).unwrap();
        let mapping = Mapping::build("generic", &spec).unwrap();
        Arc::new(FrameLayout::new(&spec, &mapping).unwrap())
    }

    fn origin() -> EpisodeOrigin<'static> {
        EpisodeOrigin {
            split: "train",
            source_file: "x-train.tfrecord-00000-of-00001",
            record: 3,
            offset: 99,
        }
    }

    fn episode(action_len: usize) -> Example {
        let mut b = ExampleBuilder::new();
        let depth: Vec<Bytes> = (0..2)
            .map(|t| zlib(&[t as f64, 0.5, -1.0, 1e300].map(f64::to_le_bytes).concat()))
            .collect();
        b.floats("steps/action", (0..action_len).map(|i| i as f32).collect())
            .bytes("steps/depth", depth)
            .bytes(
                "steps/code",
                vec![
                    Bytes::from((-2i16).to_le_bytes().to_vec()),
                    Bytes::from(7i16.to_le_bytes().to_vec()),
                ],
            )
            // 0x3c00 = 1.0 and 0xc000 = -2.0 in IEEE half precision.
            .bytes(
                "steps/half",
                vec![
                    Bytes::from_static(&[0x00, 0x3c]),
                    Bytes::from_static(&[0x00, 0xc0]),
                ],
            )
            .ints("steps/flag", vec![1, 0])
            .ints("steps/big", vec![-1, 5])
            .ints("episode_id", vec![42]);
        decode_example(Bytes::from(b.encode())).unwrap()
    }

    #[test]
    fn decodes_every_encoding_and_dtype() {
        let mut b = BatchBuilder::new(layout());
        assert_eq!(b.push_episode(&episode(4), &origin(), 10).unwrap(), 2);
        let (frames, episodes) = b.take();
        assert_eq!(frames.num_rows(), 2);
        // action is consumed by the generic mapping; the rest keep their keys.
        assert!(frames.column_by_name("steps/action").is_none());
        let depth = frames.column_by_name("steps/depth").unwrap();
        assert_eq!(
            depth.data_type(),
            &DataType::FixedSizeList(Arc::new(Field::new_list_field(DataType::Float64, true)), 4)
        );
        let d = depth.as_fixed_size_list().value(1);
        assert_eq!(
            d.as_primitive::<arrow::datatypes::Float64Type>()
                .values()
                .to_vec(),
            vec![1.0, 0.5, -1.0, 1e300]
        );
        let code = frames
            .column_by_name("steps/code")
            .unwrap()
            .as_primitive::<arrow::datatypes::Int16Type>();
        assert_eq!(code.values().to_vec(), vec![-2, 7]);
        let half = frames
            .column_by_name("steps/half")
            .unwrap()
            .as_primitive::<arrow::datatypes::Float32Type>();
        assert_eq!(half.values().to_vec(), vec![1.0, -2.0]);
        let big = frames
            .column_by_name("steps/big")
            .unwrap()
            .as_primitive::<arrow::datatypes::UInt64Type>();
        assert_eq!(
            big.values().to_vec(),
            vec![u64::MAX, 5],
            "uint64 is bit-cast from int64 as TFDS writes it"
        );
        let flag = frames.column_by_name("steps/flag").unwrap().as_boolean();
        assert!(flag.value(0) && !flag.value(1));
        // Derived flags when the source has none.
        let first = frames.column_by_name("is_first").unwrap().as_boolean();
        assert!(first.value(0) && !first.value(1));
        assert_eq!(
            frames
                .column_by_name("episode_id")
                .unwrap()
                .as_string::<i32>()
                .value(0),
            "x-train.tfrecord-00000-of-00001#3"
        );
        let eid = episodes
            .column_by_name("episode_id")
            .unwrap()
            .as_string::<i32>();
        assert_eq!(eid.value(0), "x-train.tfrecord-00000-of-00001#3");
        // The source's own top-level `episode_id` does not overwrite the canonical one.
        let src_id = episodes.column_by_name("source/episode_id").unwrap();
        assert_eq!(
            src_id
                .as_primitive::<arrow::datatypes::Int32Type>()
                .value(0),
            42
        );
        let note = episodes.column_by_name("note").unwrap();
        assert!(note.is_null(0), "an absent episode field is NULL");
    }

    #[test]
    fn a_bad_episode_appends_nothing() {
        let mut b = BatchBuilder::new(layout());
        let err = b.push_episode(&episode(6), &origin(), 10).unwrap_err();
        assert_eq!(err.key(), Some("steps/action"));
        assert!(err.to_string().contains("steps/action has 3"), "{err}");
        assert_eq!(b.frame_rows(), 0);
        b.push_episode(&episode(4), &origin(), 10).unwrap();
        let (frames, episodes) = b.take();
        assert_eq!((frames.num_rows(), episodes.num_rows()), (2, 1));
    }
}
