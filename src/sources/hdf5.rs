//! LIBERO and robomimic HDF5 files (formats.md §4), read with the pure-Rust `hdf5-reader`, as
//! canonical frame and episode rows: one episode per `data/demo_<i>` group, demos in numeric
//! order.
//!
//! Every dataset of a demo whose first dimension is the step count becomes a column under its
//! path in the demo (`actions`, `obs/joint_states`, `next_obs/robot0_eef_pos`), in its own dtype
//! (float64 stays Float64); uint8 image arrays `(T, H, W, C)` under `obs/` and `next_obs/`
//! become image columns of losslessly encoded PNG (see `schemas/README.md`). Demo attributes
//! become episode columns `attr/<name>`, the `data` group's `data.attr/<name>`, robomimic's
//! `mask/<filter_key>` lists a `masks` column.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    new_null_array, Array, ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array,
    Float64Array, Int16Array, Int32Array, Int64Array, Int8Array, ListArray, StringArray,
    StructArray, UInt16Array, UInt32Array, UInt64Array, UInt8Array,
};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use arrow::record_batch::RecordBatch;
use hdf5_reader::{Datatype, Hdf5File};

use crate::schema;

/// Which writer's layout a file follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Hdf5Layout {
    /// LIBERO `*_demo.hdf5` (`obs/agentview_rgb`, `ee_*`, `problem_info`, opengl images).
    Libero,
    /// robomimic (`obs/` + `next_obs/`, `robot0_*`, `mask/<filter_key>`, upright images).
    Robomimic,
}

/// LIBERO and robomimic record at robosuite's default `control_freq` of 20 Hz (formats.md §4).
pub const ROBOSUITE_CONTROL_HZ: f32 = 20.0;

/// Errors about a whole file (the unit fails; nothing is written).
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    #[error("{path}: not a readable HDF5 file: {source}")]
    Open {
        path: PathBuf,
        source: hdf5_reader::error::Error,
    },
    #[error("{path}: no `data` group (expected data/demo_<i> groups as LIBERO and robomimic write them)")]
    NoDataGroup { path: PathBuf },
    #[error("{path}: {what}: {source}")]
    Read {
        path: PathBuf,
        what: String,
        source: hdf5_reader::error::Error,
    },
}

/// Why one demo could not be used; the caller names the file.
#[derive(Debug, Clone, thiserror::Error)]
pub enum DemoError {
    #[error("{dataset}: cannot read: {message}")]
    Read { dataset: String, message: String },
    #[error("{dataset} has {found} rows but {reference} has {expected}: step counts disagree")]
    Rows {
        dataset: String,
        found: u64,
        reference: String,
        expected: u64,
    },
    #[error("{dataset}: {message}")]
    Unsupported { dataset: String, message: String },
    #[error("its datasets differ from the first demo of the file ({0})")]
    Layout(String),
}

impl DemoError {
    /// The HDF5 dataset path the error concerns, if one.
    pub fn dataset(&self) -> Option<&str> {
        match self {
            DemoError::Read { dataset, .. }
            | DemoError::Rows { dataset, .. }
            | DemoError::Unsupported { dataset, .. } => Some(dataset),
            DemoError::Layout(_) => None,
        }
    }
}

/// An attribute value, as flowret stores it.
#[derive(Debug, Clone, PartialEq)]
pub enum AttrValue {
    Int(i64),
    Float(f64),
    Text(String),
    Floats(Vec<f64>),
}

/// An open HDF5 source file.
pub struct Hdf5Source {
    pub path: PathBuf,
    file: Hdf5File,
    /// `data/demo_<i>` names in numeric order.
    pub demos: Vec<(u64, String)>,
    /// Attributes of the `data` group.
    pub data_attrs: Vec<(String, AttrValue)>,
    /// robomimic filter keys per demo name.
    pub masks: HashMap<String, Vec<String>>,
}

fn attr_value(a: &hdf5_reader::Attribute) -> Option<AttrValue> {
    match &a.datatype {
        Datatype::String { .. } | Datatype::VarLen { .. } => {
            a.read_string().ok().map(AttrValue::Text)
        }
        Datatype::FloatingPoint { .. } if a.shape.is_empty() => {
            a.read_as_f64().ok().map(AttrValue::Float)
        }
        Datatype::FixedPoint { .. } if a.shape.is_empty() => a
            .read_scalar::<i64>()
            .ok()
            .or_else(|| a.read_as_f64().ok().map(|f| f as i64))
            .map(AttrValue::Int),
        Datatype::FloatingPoint { .. } | Datatype::FixedPoint { .. } => {
            a.read_1d::<f64>().ok().map(AttrValue::Floats)
        }
        _ => None,
    }
}

impl Hdf5Source {
    /// Opens a file and lists its demos, attributes and masks.
    pub fn open(path: &Path) -> Result<Self, FileError> {
        let file = Hdf5File::open(path).map_err(|source| FileError::Open {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_file(file, path)
    }

    /// As [`Hdf5Source::open`], from the file's bytes in memory (`path` names it in errors).
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, FileError> {
        let file = Hdf5File::from_bytes(bytes).map_err(|source| FileError::Open {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_file(file, path)
    }

    fn from_file(file: Hdf5File, path: &Path) -> Result<Self, FileError> {
        let data = file.group("data").map_err(|_| FileError::NoDataGroup {
            path: path.to_path_buf(),
        })?;
        let read = |what: &str| {
            let what = what.to_string();
            let path = path.to_path_buf();
            move |source| FileError::Read {
                path: path.clone(),
                what: what.clone(),
                source,
            }
        };
        let (groups, _) = data.member_names().map_err(read("listing data/"))?;
        let mut demos: Vec<(u64, String)> = groups
            .into_iter()
            .filter_map(|g| {
                g.strip_prefix("demo_")
                    .and_then(|n| n.parse().ok())
                    .map(|n| (n, g))
            })
            .collect();
        demos.sort();
        let mut data_attrs: Vec<(String, AttrValue)> = data
            .attributes()
            .map_err(read("attributes of data/"))?
            .iter()
            .filter_map(|a| attr_value(a).map(|v| (a.name.clone(), v)))
            .collect();
        data_attrs.sort_by(|a, b| a.0.cmp(&b.0));
        let mut masks: HashMap<String, Vec<String>> = HashMap::new();
        if let Ok(mask) = file.group("mask") {
            let (_, keys) = mask.member_names().map_err(read("listing mask/"))?;
            for key in keys {
                let ds = mask.dataset(&key).map_err(read(&format!("mask/{key}")))?;
                for demo in ds.read_strings().map_err(read(&format!("mask/{key}")))? {
                    masks
                        .entry(demo.trim_end_matches('\0').to_string())
                        .or_default()
                        .push(key.clone());
                }
            }
            masks.values_mut().for_each(|v| v.sort());
        }
        Ok(Hdf5Source {
            path: path.to_path_buf(),
            file,
            demos,
            data_attrs,
            masks,
        })
    }

    /// A `data` attribute as text.
    pub fn data_attr_text(&self, name: &str) -> Option<&str> {
        self.data_attrs
            .iter()
            .find(|(n, _)| n == name)
            .and_then(|(_, v)| match v {
                AttrValue::Text(s) => Some(s.as_str()),
                _ => None,
            })
    }
}

/// Element types of HDF5 numeric datasets flowret stores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Elem {
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F32,
    F64,
}

impl Elem {
    fn of(dt: &Datatype) -> Option<Elem> {
        Some(match dt {
            Datatype::FixedPoint {
                size: 1,
                signed: false,
                ..
            } => Elem::U8,
            Datatype::FixedPoint {
                size: 1,
                signed: true,
                ..
            } => Elem::I8,
            Datatype::FixedPoint {
                size: 2,
                signed: false,
                ..
            } => Elem::U16,
            Datatype::FixedPoint {
                size: 2,
                signed: true,
                ..
            } => Elem::I16,
            Datatype::FixedPoint {
                size: 4,
                signed: false,
                ..
            } => Elem::U32,
            Datatype::FixedPoint {
                size: 4,
                signed: true,
                ..
            } => Elem::I32,
            Datatype::FixedPoint {
                size: 8,
                signed: false,
                ..
            } => Elem::U64,
            Datatype::FixedPoint {
                size: 8,
                signed: true,
                ..
            } => Elem::I64,
            Datatype::FloatingPoint { size: 4, .. } => Elem::F32,
            Datatype::FloatingPoint { size: 8, .. } => Elem::F64,
            Datatype::Enum { base, .. } => return Elem::of(base),
            _ => return None,
        })
    }

    fn width(self) -> usize {
        match self {
            Elem::U8 | Elem::I8 => 1,
            Elem::U16 | Elem::I16 => 2,
            Elem::U32 | Elem::I32 | Elem::F32 => 4,
            Elem::U64 | Elem::I64 | Elem::F64 => 8,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Elem::U8 => "uint8",
            Elem::I8 => "int8",
            Elem::U16 => "uint16",
            Elem::I16 => "int16",
            Elem::U32 => "uint32",
            Elem::I32 => "int32",
            Elem::U64 => "uint64",
            Elem::I64 => "int64",
            Elem::F32 => "float32",
            Elem::F64 => "float64",
        }
    }
}

/// Native-endian bytes as an Arrow array of `elem`.
fn numeric(elem: Elem, b: &[u8]) -> ArrayRef {
    macro_rules! arr {
        ($t:ty, $a:ty) => {
            Arc::new(<$a>::from(
                b.chunks_exact(std::mem::size_of::<$t>())
                    .map(|c| <$t>::from_ne_bytes(c.try_into().expect("sized chunk")))
                    .collect::<Vec<$t>>(),
            ))
        };
    }
    match elem {
        Elem::U8 => Arc::new(UInt8Array::from(b.to_vec())),
        Elem::I8 => arr!(i8, Int8Array),
        Elem::U16 => arr!(u16, UInt16Array),
        Elem::I16 => arr!(i16, Int16Array),
        Elem::U32 => arr!(u32, UInt32Array),
        Elem::I32 => arr!(i32, Int32Array),
        Elem::U64 => arr!(u64, UInt64Array),
        Elem::I64 => arr!(i64, Int64Array),
        Elem::F32 => arr!(f32, Float32Array),
        Elem::F64 => arr!(f64, Float64Array),
    }
}

fn as_f64(elem: Elem, b: &[u8]) -> Vec<f64> {
    let a = numeric(elem, b);
    let a = arrow::compute::cast(&a, &DataType::Float64).expect("numeric to f64");
    a.as_any()
        .downcast_ref::<Float64Array>()
        .expect("f64")
        .values()
        .to_vec()
}

/// One per-step dataset of a demo, read whole.
struct StepArray {
    /// Path inside the demo group (`obs/agentview_rgb`).
    name: String,
    elem: Elem,
    /// Full shape; `shape[0]` is the step count.
    shape: Vec<u64>,
    bytes: Vec<u8>,
}

impl StepArray {
    fn per_step(&self) -> usize {
        self.shape[1..].iter().product::<u64>() as usize
    }

    fn is_image(&self) -> bool {
        let in_obs = self.name.starts_with("obs/") || self.name.starts_with("next_obs/");
        let channels = match self.shape.len() {
            3 => Some(1),
            4 => Some(self.shape[3]),
            _ => None,
        };
        in_obs && self.elem == Elem::U8 && matches!(channels, Some(1 | 3 | 4))
    }
}

/// A demo read from its file.
pub struct Demo {
    pub index: u64,
    pub name: String,
    pub address: u64,
    pub steps: usize,
    arrays: Vec<StepArray>,
    attrs: Vec<(String, AttrValue)>,
}

fn collect(
    group: &hdf5_reader::group::Group,
    prefix: &str,
    demo: &str,
    out: &mut Vec<StepArray>,
) -> Result<(), DemoError> {
    let path = |name: &str| format!("data/{demo}/{prefix}{name}");
    let (groups, datasets) = group.members().map_err(|e| DemoError::Read {
        dataset: path(""),
        message: e.to_string(),
    })?;
    for ds in datasets {
        let name = format!("{prefix}{}", ds.name());
        let full = format!("data/{demo}/{name}");
        let Some(elem) = Elem::of(ds.dtype()) else {
            return Err(DemoError::Unsupported {
                dataset: full,
                message: format!("datatype {:?} is not numeric", ds.dtype()),
            });
        };
        let shape = ds.shape().to_vec();
        if shape.is_empty() {
            return Err(DemoError::Unsupported {
                dataset: full,
                message: "scalar dataset, expected one row per step".into(),
            });
        }
        let bytes = ds.read_native_bytes().map_err(|e| DemoError::Read {
            dataset: full.clone(),
            message: e.to_string(),
        })?;
        let expected = shape.iter().product::<u64>() as usize * elem.width();
        if bytes.len() != expected {
            return Err(DemoError::Read {
                dataset: full,
                message: format!("{} bytes, shape {shape:?} needs {expected}", bytes.len()),
            });
        }
        out.push(StepArray {
            name,
            elem,
            shape,
            bytes,
        });
    }
    for g in groups {
        let sub = format!("{prefix}{}/", g.name());
        collect(&g, &sub, demo, out)?;
    }
    Ok(())
}

impl Hdf5Source {
    /// Reads one demo whole and checks its step counts agree (`actions` is the reference).
    pub fn read_demo(&self, index: u64, name: &str) -> Result<Demo, DemoError> {
        let gpath = format!("data/{name}");
        let group = self.file.group(&gpath).map_err(|e| DemoError::Read {
            dataset: gpath.clone(),
            message: e.to_string(),
        })?;
        let mut arrays = Vec::new();
        collect(&group, "", name, &mut arrays)?;
        arrays.sort_by(|a, b| a.name.cmp(&b.name));
        let reference = arrays
            .iter()
            .find(|a| a.name == "actions")
            .or(arrays.first())
            .ok_or_else(|| DemoError::Unsupported {
                dataset: gpath.clone(),
                message: "demo holds no datasets".into(),
            })?;
        let steps = reference.shape[0];
        if let Some(bad) = arrays.iter().find(|a| a.shape[0] != steps) {
            return Err(DemoError::Rows {
                dataset: format!("{gpath}/{}", bad.name),
                found: bad.shape[0],
                reference: format!("{gpath}/{}", reference.name),
                expected: steps,
            });
        }
        let mut attrs: Vec<(String, AttrValue)> = group
            .attributes()
            .map_err(|e| DemoError::Read {
                dataset: gpath.clone(),
                message: e.to_string(),
            })?
            .iter()
            .filter_map(|a| attr_value(a).map(|v| (a.name.clone(), v)))
            .collect();
        attrs.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Demo {
            index,
            name: name.to_string(),
            address: group.address(),
            steps: steps as usize,
            arrays,
            attrs,
        })
    }
}

/// How a file's demos fill the canonical columns.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Hdf5Mapping {
    pub layout: Hdf5Layout,
    /// Flip camera pictures vertically (LIBERO's opengl frames to upright).
    pub flip_images: bool,
}

struct Canonical {
    state: &'static [&'static str],
    ee_pos: &'static str,
    cameras_primary: &'static str,
}

const LIBERO: Canonical = Canonical {
    state: &["obs/ee_states", "obs/gripper_states"],
    ee_pos: "obs/ee_pos",
    cameras_primary: "agentview_rgb",
};
const ROBOMIMIC: Canonical = Canonical {
    state: &[
        "obs/robot0_eef_pos",
        "obs/robot0_eef_quat",
        "obs/robot0_gripper_qpos",
    ],
    ee_pos: "obs/robot0_eef_pos",
    cameras_primary: "agentview_image",
};

/// PNG compression for raw camera arrays: fast, since pixels are encoded once per ingest and
/// decoded often; the format stays lossless whatever the level.
const PNG_COMPRESSION: image::codecs::png::CompressionType =
    image::codecs::png::CompressionType::Fast;

fn encode_png(pixels: &[u8], h: u32, w: u32, c: u32, flip: bool) -> Result<Vec<u8>, String> {
    let row = (w * c) as usize;
    let flipped: Vec<u8>;
    let data = if flip {
        flipped = pixels.chunks_exact(row).rev().flatten().copied().collect();
        &flipped[..]
    } else {
        pixels
    };
    let color = match c {
        1 => image::ExtendedColorType::L8,
        3 => image::ExtendedColorType::Rgb8,
        _ => image::ExtendedColorType::Rgba8,
    };
    let mut out = Vec::new();
    let enc = image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        PNG_COMPRESSION,
        image::codecs::png::FilterType::Adaptive,
    );
    image::ImageEncoder::write_image(enc, data, w, h, color).map_err(|e| e.to_string())?;
    Ok(out)
}

fn vector(arrays: &[&StepArray], steps: usize) -> Option<(ArrayRef, usize)> {
    let width: usize = arrays.iter().map(|a| a.per_step()).sum();
    let mut vals = Vec::with_capacity(width * steps);
    let per: Vec<Vec<f64>> = arrays.iter().map(|a| as_f64(a.elem, &a.bytes)).collect();
    for t in 0..steps {
        for (a, v) in arrays.iter().zip(&per) {
            let n = a.per_step();
            vals.extend(v[t * n..(t + 1) * n].iter().map(|x| *x as f32));
        }
    }
    let item = Arc::new(Field::new_list_field(DataType::Float32, true));
    Some((
        Arc::new(FixedSizeListArray::new(
            item,
            width as i32,
            Arc::new(Float32Array::from(vals)),
            None,
        )),
        width,
    ))
}

fn repeat_str(s: &str, n: usize) -> ArrayRef {
    Arc::new(StringArray::from(vec![s; n]))
}

/// Builds one demo's frames and episode rows.
pub fn demo_batches(
    src: &Hdf5Source,
    demo: &Demo,
    mapping: &Hdf5Mapping,
    language: Option<&str>,
) -> Result<(RecordBatch, RecordBatch), DemoError> {
    let canon = match mapping.layout {
        Hdf5Layout::Libero => &LIBERO,
        Hdf5Layout::Robomimic => &ROBOMIMIC,
    };
    let t = demo.steps;
    let file_name = src.path.file_name().and_then(|s| s.to_str()).unwrap_or("");
    let episode_id = format!("{file_name}#{}", demo.name);
    let split = match src.masks.get(&demo.name) {
        Some(keys) if keys.iter().any(|k| k == "valid") => "valid",
        _ => "train",
    };
    let get = |name: &str| demo.arrays.iter().find(|a| a.name == name);
    let flags = |f: &dyn Fn(usize) -> bool| -> ArrayRef {
        Arc::new(BooleanArray::from((0..t).map(f).collect::<Vec<_>>()))
    };
    let mut fields: Vec<Field> = schema::frame_key_fields();
    let is_terminal: ArrayRef = match get("dones") {
        Some(d) => Arc::new(BooleanArray::from(
            as_f64(d.elem, &d.bytes)
                .iter()
                .map(|x| *x != 0.0)
                .collect::<Vec<_>>(),
        )),
        None => flags(&|_| false),
    };
    let reward: ArrayRef = match get("rewards") {
        Some(r) => Arc::new(Float32Array::from(
            as_f64(r.elem, &r.bytes)
                .iter()
                .map(|x| *x as f32)
                .collect::<Vec<_>>(),
        )),
        None => new_null_array(&DataType::Float32, t),
    };
    let mut cols: Vec<ArrayRef> = vec![
        repeat_str(split, t),
        repeat_str(&episode_id, t),
        Arc::new(UInt32Array::from((0..t as u32).collect::<Vec<_>>())),
        Arc::new(UInt32Array::from(vec![t as u32; t])),
        flags(&|i| i == 0),
        flags(&|i| i + 1 == t),
        is_terminal,
        reward,
        new_null_array(&DataType::Float32, t),
        Arc::new(StringArray::from(vec![language; t])),
    ];
    let state_parts: Option<Vec<&StepArray>> = canon.state.iter().map(|n| get(n)).collect();
    let canonical: [(&str, Option<Vec<&StepArray>>); 3] = [
        ("state", state_parts),
        ("action", get("actions").map(|a| vec![a])),
        ("ee_pos", get(canon.ee_pos).map(|a| vec![a])),
    ];
    for (name, parts) in canonical {
        if let Some((arr, width)) = parts.and_then(|p| vector(&p, t)) {
            fields.push(Field::new(name, schema::vector_type(width), false));
            cols.push(arr);
        }
    }
    // Cameras first (primary first), then every other per-step dataset under its path.
    let mut images: Vec<&StepArray> = demo.arrays.iter().filter(|a| a.is_image()).collect();
    images.sort_by_key(|a| {
        (
            a.name != format!("obs/{}", canon.cameras_primary),
            a.name.clone(),
        )
    });
    for a in &images {
        let (h, w) = (a.shape[1] as u32, a.shape[2] as u32);
        let c = if a.shape.len() == 4 {
            a.shape[3] as u32
        } else {
            1
        };
        let per = a.per_step();
        let mut pngs = Vec::with_capacity(t);
        for s in 0..t {
            let png = encode_png(
                &a.bytes[s * per..(s + 1) * per],
                h,
                w,
                c,
                mapping.flip_images,
            )
            .map_err(|m| DemoError::Unsupported {
                dataset: format!("data/{}/{}", demo.name, a.name),
                message: m,
            })?;
            pngs.push(png);
        }
        let column = a.name.strip_prefix("obs/").unwrap_or(&a.name).to_string();
        fields.push(
            Field::new(column, schema::image_type(), false).with_metadata(HashMap::from([(
                schema::META_SOURCE_KEY.to_string(),
                a.name.clone(),
            )])),
        );
        cols.push(Arc::new(StructArray::new(
            schema::image_fields(),
            vec![
                Arc::new(BinaryArray::from_iter_values(pngs.iter())),
                repeat_str("png", t),
                Arc::new(UInt32Array::from(vec![h; t])),
                Arc::new(UInt32Array::from(vec![w; t])),
            ],
            None,
        )));
    }
    for a in demo.arrays.iter().filter(|a| !a.is_image()) {
        let values = numeric(a.elem, &a.bytes);
        let md = HashMap::from([
            (
                schema::META_SOURCE_KEY.to_string(),
                format!("data/<demo>/{}", a.name),
            ),
            (
                schema::META_SOURCE_DTYPE.to_string(),
                a.elem.name().to_string(),
            ),
        ]);
        let (ty, arr): (DataType, ArrayRef) = if a.shape.len() == 1 {
            (values.data_type().clone(), values)
        } else {
            let item = Arc::new(Field::new_list_field(values.data_type().clone(), true));
            let per = a.per_step() as i32;
            (
                DataType::FixedSizeList(item.clone(), per),
                Arc::new(FixedSizeListArray::new(item, per, values, None)),
            )
        };
        let md = if a.shape.len() > 2 {
            let mut md = md;
            md.insert(
                schema::META_SHAPE.into(),
                serde_json::to_string(&a.shape[1..]).unwrap_or_default(),
            );
            md
        } else {
            md
        };
        let name = if fields.iter().any(|f| f.name() == &a.name) {
            format!("source/{}", a.name)
        } else {
            a.name.clone()
        };
        fields.push(Field::new(name, ty, false).with_metadata(md));
        cols.push(arr);
    }
    let mut md = schema::table_metadata("frames");
    md.insert(
        "flowret.mapping".into(),
        serde_json::to_string(mapping).unwrap_or_default(),
    );
    let frames = RecordBatch::try_new(Arc::new(Schema::new_with_metadata(fields, md)), cols)
        .map_err(|e| DemoError::Unsupported {
            dataset: format!("data/{}", demo.name),
            message: e.to_string(),
        })?;

    // The episode row.
    let mut efields = schema::episode_key_fields();
    let mut ecols: Vec<ArrayRef> = vec![
        repeat_str(split, 1),
        repeat_str(&episode_id, 1),
        repeat_str(file_name, 1),
        Arc::new(UInt64Array::from(vec![demo.index])),
        Arc::new(UInt64Array::from(vec![demo.address])),
        Arc::new(UInt32Array::from(vec![t as u32])),
        Arc::new(StringArray::from(vec![language])),
        repeat_str(
            match mapping.layout {
                Hdf5Layout::Libero => "libero",
                Hdf5Layout::Robomimic => "robomimic",
            },
            1,
        ),
        Arc::new(Float32Array::from(vec![ROBOSUITE_CONTROL_HZ])),
    ];
    let masks = src.masks.get(&demo.name).cloned().unwrap_or_default();
    efields.push(Field::new(
        "masks",
        DataType::List(Arc::new(Field::new_list_field(DataType::Utf8, true))),
        false,
    ));
    ecols.push(Arc::new(ListArray::new(
        Arc::new(Field::new_list_field(DataType::Utf8, true)),
        OffsetBuffer::from_lengths([masks.len()]),
        Arc::new(StringArray::from(masks)),
        None,
    )));
    efields.push(Field::new("image_convention", DataType::Utf8, true));
    ecols.push(Arc::new(StringArray::from(vec![
        src.data_attr_text("macros_image_convention")
    ])));
    efields.push(Field::new("images_flipped", DataType::Boolean, false));
    ecols.push(Arc::new(BooleanArray::from(vec![mapping.flip_images])));
    for (prefix, attrs) in [("data.attr/", &src.data_attrs), ("attr/", &demo.attrs)] {
        for (name, v) in attrs {
            let (ty, arr): (DataType, ArrayRef) = match v {
                AttrValue::Int(i) => (DataType::Int64, Arc::new(Int64Array::from(vec![*i]))),
                AttrValue::Float(f) => (DataType::Float64, Arc::new(Float64Array::from(vec![*f]))),
                AttrValue::Text(s) => (
                    DataType::Utf8,
                    Arc::new(StringArray::from(vec![s.as_str()])),
                ),
                AttrValue::Floats(v) => {
                    let item = Arc::new(Field::new_list_field(DataType::Float64, true));
                    (
                        DataType::List(item.clone()),
                        Arc::new(ListArray::new(
                            item,
                            OffsetBuffer::from_lengths([v.len()]),
                            Arc::new(Float64Array::from(v.clone())),
                            None,
                        )),
                    )
                }
            };
            efields.push(Field::new(format!("{prefix}{name}"), ty, true));
            ecols.push(arr);
        }
    }
    let episodes = RecordBatch::try_new(
        Arc::new(Schema::new_with_metadata(
            efields,
            schema::table_metadata("episodes"),
        )),
        ecols,
    )
    .map_err(|e| DemoError::Unsupported {
        dataset: format!("data/{}", demo.name),
        message: e.to_string(),
    })?;
    Ok((frames, episodes))
}

/// The language instruction of a file: LIBERO's `problem_info.language_instruction`, else the
/// task words of a `*_demo.hdf5` name (scene prefix dropped), as LIBERO derives it; robomimic
/// files have none.
pub fn language_of(src: &Hdf5Source, layout: Hdf5Layout) -> Option<String> {
    if layout != Hdf5Layout::Libero {
        return None;
    }
    if let Some(info) = src.data_attr_text("problem_info") {
        if let Some(l) = serde_json::from_str::<serde_json::Value>(info)
            .ok()
            .and_then(|v| v["language_instruction"].as_str().map(str::to_string))
        {
            return Some(l);
        }
    }
    let stem = src.path.file_stem()?.to_str()?;
    let task = stem.strip_suffix("_demo").unwrap_or(stem);
    // Scene prefixes are upper-case words (`KITCHEN_SCENE3_`); the task words are lower case.
    let words: Vec<&str> = task
        .split('_')
        .skip_while(|w| w.chars().any(|c| c.is_ascii_uppercase()))
        .collect();
    Some(words.join(" "))
}

/// True when two frames schemas store the same columns with the same types.
pub fn same_columns(a: &SchemaRef, b: &SchemaRef) -> bool {
    a.fields().len() == b.fields().len()
        && a.fields()
            .iter()
            .zip(b.fields())
            .all(|(x, y)| x.name() == y.name() && x.data_type() == y.data_type())
}
