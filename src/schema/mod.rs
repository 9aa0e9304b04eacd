//! flowret's canonical table schemas, in code. `schemas/*.md` documents the same columns for a
//! user opening the Parquet in another tool; a test checks the two agree.
//!
//! Every Parquet file flowret writes carries `flowret.schema` (the table name) and
//! `flowret.schema_version` (`MAJOR.MINOR`) in its key-value metadata. A minor bump only adds
//! columns or widens what a column may hold, so every file of an older minor version is still
//! a valid file of the newer one; a reader refuses a file whose major version is newer than
//! its own.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::datatypes::{DataType, Field, Fields, Schema};

/// Version of the frames / episodes schemas this binary writes and reads.
pub const SCHEMA_VERSION: &str = "1.0";
/// Parquet key-value metadata key naming the table a file belongs to.
pub const META_TABLE: &str = "flowret.schema";
/// Parquet key-value metadata key holding [`SCHEMA_VERSION`].
pub const META_VERSION: &str = "flowret.schema_version";
/// Field metadata key holding the source's own name for a column.
pub const META_SOURCE_KEY: &str = "flowret.source_key";
/// Field metadata key holding the source dtype (TFDS dtype name).
pub const META_SOURCE_DTYPE: &str = "flowret.source_dtype";
/// Field metadata key holding a tensor's per-step shape as JSON, for multi-dimensional tensors
/// stored flattened.
pub const META_SHAPE: &str = "flowret.shape";

/// Errors about schema versions.
#[derive(Debug, thiserror::Error)]
pub enum SchemaError {
    /// The file was written by a newer flowret whose schema this binary cannot read.
    #[error("{path}: schema {table} version {found} is newer than this flowret reads ({SCHEMA_VERSION}); upgrade flowret")]
    NewerMajor {
        path: String,
        table: String,
        found: String,
    },
    /// The version string is malformed.
    #[error("{path}: malformed {META_VERSION} {found:?}")]
    Malformed { path: String, found: String },
}

fn major(v: &str) -> Option<u32> {
    v.split('.').next()?.parse().ok()
}

/// Checks a file's key-value metadata: files with no flowret version (written by other tools)
/// and files of this major version pass; a newer major version is refused.
pub fn check_version(path: &str, metadata: &HashMap<String, String>) -> Result<(), SchemaError> {
    let Some(found) = metadata.get(META_VERSION) else {
        return Ok(());
    };
    let ours = major(SCHEMA_VERSION).expect("SCHEMA_VERSION is MAJOR.MINOR");
    match major(found) {
        None => Err(SchemaError::Malformed {
            path: path.into(),
            found: found.clone(),
        }),
        Some(m) if m > ours => Err(SchemaError::NewerMajor {
            path: path.into(),
            table: metadata.get(META_TABLE).cloned().unwrap_or_default(),
            found: found.clone(),
        }),
        Some(_) => Ok(()),
    }
}

/// File-level metadata for a table of this schema version.
pub fn table_metadata(table: &str) -> HashMap<String, String> {
    HashMap::from([
        (META_TABLE.to_string(), table.to_string()),
        (META_VERSION.to_string(), table_version(table).to_string()),
    ])
}

/// Version of the `flows` table: 1.1 stores the field on a grid coarser than the one it was
/// estimated at (block means, still in pixels of the estimation resolution) and records that
/// resolution; a 1.0 file is a 1.1 file whose two grids are the same.
pub const FLOWS_SCHEMA_VERSION: &str = "1.1";
/// Key of the flows files' metadata holding the flow stage's configuration (JSON): the flow
/// resolution, the stored grid and precision, which every reader of the field needs.
pub const META_FLOW: &str = "flowret.flow";

/// Version of the `manifest` table: 1.1 adds `weight`, the sampling weight of a row (NULL in
/// 1.0 files, which read as weight 1).
pub const MANIFEST_SCHEMA_VERSION: &str = "1.1";

/// The schema version files of `table` are written with: [`SCHEMA_VERSION`], or a later minor
/// version of it for a table that has gained one (same major version, so every reader of
/// major version 1 reads them).
pub fn table_version(table: &str) -> &'static str {
    match table {
        "flows" => FLOWS_SCHEMA_VERSION,
        "manifest" => MANIFEST_SCHEMA_VERSION,
        _ => SCHEMA_VERSION,
    }
}

/// `FixedSizeList<Float32, n>`, the type of every canonical vector column.
pub fn vector_type(n: usize) -> DataType {
    DataType::FixedSizeList(
        Arc::new(Field::new_list_field(DataType::Float32, true)),
        n as i32,
    )
}

/// The fields of an image column: the encoded bytes exactly as the source stored them, the
/// format sniffed from their magic bytes, and the size read from their header.
pub fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, false),
        Field::new("format", DataType::Utf8, false),
        Field::new("height", DataType::UInt32, true),
        Field::new("width", DataType::UInt32, true),
    ])
}

/// Type of an image column.
pub fn image_type() -> DataType {
    DataType::Struct(image_fields())
}

/// The camera column a stage reads from a frames file of `schema`: `wanted` if the file has
/// it, else (when `None`) the file's primary camera, its first image column. The error says
/// what is missing and lists the file's cameras; the caller prefixes the file.
pub fn pick_camera(schema: &Schema, wanted: Option<&str>) -> Result<String, String> {
    let cameras: Vec<&str> = schema
        .fields()
        .iter()
        .filter(|f| f.data_type() == &image_type())
        .map(|f| f.name().as_str())
        .collect();
    match wanted {
        Some(c) if cameras.contains(&c) => Ok(c.to_string()),
        Some(c) => Err(format!(
            "no camera column {c:?}; its cameras are {cameras:?}"
        )),
        None => cameras
            .first()
            .map(|c| c.to_string())
            .ok_or_else(|| "no camera (image) column".to_string()),
    }
}

/// Width of `ee_pos`.
pub const EE_POS_WIDTH: usize = 3;

/// The columns of a flows file, in order: the frame key, the camera, the effective gap, the
/// field's size, the field (`item` is Float16 or Float32; `2 * height * width` values,
/// row-major, `u` then `v` per pixel) and its largest and mean magnitude.
pub fn flow_fields(item: DataType, width: u32, height: u32) -> Vec<Field> {
    let n = 2 * width as i32 * height as i32;
    vec![
        Field::new("split", DataType::Utf8, false),
        Field::new("episode_id", DataType::Utf8, false),
        Field::new("step", DataType::UInt32, false),
        Field::new("camera", DataType::Utf8, false),
        Field::new("k_effective", DataType::UInt32, false),
        Field::new("height", DataType::UInt32, false),
        Field::new("width", DataType::UInt32, false),
        Field::new(
            "flow",
            DataType::FixedSizeList(Arc::new(Field::new_list_field(item, true)), n),
            false,
        ),
        Field::new("max_magnitude", DataType::Float32, false),
        Field::new("mean_magnitude", DataType::Float32, false),
    ]
}

/// The flows columns without the field: what an empty `flows` table shows.
pub fn flow_key_fields() -> Vec<Field> {
    flow_fields(DataType::Float32, 1, 1)
        .into_iter()
        .filter(|f| f.name() != "flow")
        .collect()
}

/// The columns of an embeddings file: the flows row's key, its gap and motion summary (so
/// retrieval filters small motion without a join), the model id and the embedding `z`
/// (the VAE's posterior mean, `latent` values).
pub fn embedding_fields(latent: usize) -> Vec<Field> {
    vec![
        Field::new("split", DataType::Utf8, false),
        Field::new("episode_id", DataType::Utf8, false),
        Field::new("step", DataType::UInt32, false),
        Field::new("camera", DataType::Utf8, false),
        // NULL for image-action models, which read frames, not flows.
        Field::new("k_effective", DataType::UInt32, true),
        Field::new("max_magnitude", DataType::Float32, true),
        Field::new("mean_magnitude", DataType::Float32, true),
        Field::new("model_id", DataType::Utf8, false),
        Field::new("z", vector_type(latent), false),
    ]
}

/// The embeddings columns without `z`: what an empty `embeddings` table shows.
pub fn embedding_key_fields() -> Vec<Field> {
    embedding_fields(1)
        .into_iter()
        .filter(|f| f.name() != "z")
        .collect()
}

/// The columns of a VAE's loss log (`vae_loss/model=<id>/loss.parquet`): one row per training step
/// and one per validation pass.
pub fn vae_loss_fields() -> Vec<Field> {
    vec![
        Field::new("model_id", DataType::Utf8, false),
        Field::new("step", DataType::UInt64, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("lr", DataType::Float64, true),
        Field::new("loss", DataType::Float32, false),
        Field::new("mse", DataType::Float32, false),
        Field::new("kl", DataType::Float32, false),
        Field::new("mse_px2", DataType::Float32, false),
    ]
}

/// The columns of a policy's loss log (`policy_loss/policy=<name>/loss.parquet`): one row per
/// training step (the SQL table adds the `policy` partition column).
pub fn policy_loss_fields() -> Vec<Field> {
    vec![
        Field::new("step", DataType::UInt64, false),
        Field::new("lr", DataType::Float64, false),
        Field::new("loss", DataType::Float32, false),
        Field::new("bc_mse", DataType::Float32, false),
        Field::new("flow_mse", DataType::Float32, false),
    ]
}

/// The columns of a retrieval manifest (`retrievals/<run>/manifest.parquet`), in order: one
/// row per transition to train on, target or retrieved.
pub fn manifest_fields() -> Vec<Field> {
    vec![
        Field::new("run", DataType::Utf8, false),
        Field::new("method", DataType::Utf8, false),
        Field::new("role", DataType::Utf8, false),
        Field::new("dataset", DataType::Utf8, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("episode_id", DataType::Utf8, false),
        Field::new("step", DataType::UInt32, false),
        Field::new("window_end", DataType::UInt32, false),
        Field::new("episode_len", DataType::UInt32, false),
        Field::new("distance", DataType::Float32, true),
        Field::new("rank", DataType::UInt64, true),
        Field::new("target_episode_id", DataType::Utf8, true),
        Field::new("target_step", DataType::UInt32, true),
        Field::new("weight", DataType::Float64, true),
    ]
}

/// A documented canonical column: name, type and nullability, as `schemas/*.md` lists them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DocumentedColumn {
    pub name: String,
    pub ty: String,
    pub nullable: bool,
}

fn type_name(dt: &DataType) -> String {
    match dt {
        DataType::FixedSizeList(f, n) => {
            format!("FixedSizeList<{}, {}>", type_name(f.data_type()), n)
        }
        DataType::Struct(_) => "Struct<image>".into(),
        other => format!("{other}"),
    }
}

/// The canonical frame columns every frames file starts with, in order.
pub fn frame_key_fields() -> Vec<Field> {
    vec![
        Field::new("split", DataType::Utf8, false),
        Field::new("episode_id", DataType::Utf8, false),
        Field::new("step", DataType::UInt32, false),
        Field::new("episode_len", DataType::UInt32, false),
        Field::new("is_first", DataType::Boolean, false),
        Field::new("is_last", DataType::Boolean, false),
        Field::new("is_terminal", DataType::Boolean, false),
        Field::new("reward", DataType::Float32, true),
        Field::new("discount", DataType::Float32, true),
        Field::new("language", DataType::Utf8, true),
    ]
}

/// The canonical episode columns every episodes file starts with, in order.
pub fn episode_key_fields() -> Vec<Field> {
    vec![
        Field::new("split", DataType::Utf8, false),
        Field::new("episode_id", DataType::Utf8, false),
        Field::new("source_file", DataType::Utf8, false),
        Field::new("source_record", DataType::UInt64, false),
        Field::new("source_offset", DataType::UInt64, false),
        Field::new("num_steps", DataType::UInt32, false),
        Field::new("language", DataType::Utf8, true),
        Field::new("mapping", DataType::Utf8, false),
        Field::new("control_hz", DataType::Float32, true),
    ]
}

/// The documented canonical columns of a table, as the code defines them (`frames` includes
/// the optional vector columns with their widths as `n`).
pub fn documented_columns(table: &str) -> Vec<DocumentedColumn> {
    let doc = |f: &Field| DocumentedColumn {
        name: f.name().clone(),
        ty: type_name(f.data_type()),
        nullable: f.is_nullable(),
    };
    match table {
        "frames" => {
            let mut cols: Vec<_> = frame_key_fields().iter().map(doc).collect();
            for name in ["state", "action"] {
                cols.push(DocumentedColumn {
                    name: name.into(),
                    ty: "FixedSizeList<Float32, n>".into(),
                    nullable: false,
                });
            }
            cols.push(DocumentedColumn {
                name: "ee_pos".into(),
                ty: type_name(&vector_type(EE_POS_WIDTH)),
                nullable: false,
            });
            cols.push(DocumentedColumn {
                name: "<camera>".into(),
                ty: type_name(&image_type()),
                nullable: false,
            });
            cols
        }
        "episodes" => episode_key_fields().iter().map(doc).collect(),
        "manifest" => manifest_fields().iter().map(doc).collect(),
        "policy_loss" => policy_loss_fields().iter().map(doc).collect(),
        "flows" => flow_fields(DataType::Float16, 1, 1)
            .iter()
            .map(|f| match f.name().as_str() {
                "flow" => DocumentedColumn {
                    name: "flow".into(),
                    ty: "FixedSizeList<Float16 or Float32, 2 * height * width>".into(),
                    nullable: false,
                },
                _ => doc(f),
            })
            .collect(),
        "embeddings" => embedding_fields(1)
            .iter()
            .map(|f| match f.name().as_str() {
                "z" => DocumentedColumn {
                    name: "z".into(),
                    ty: "FixedSizeList<Float32, latent>".into(),
                    nullable: false,
                },
                _ => doc(f),
            })
            .collect(),
        "vae_loss" => vae_loss_fields().iter().map(doc).collect(),
        _ => vec![],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newer_major_is_refused_older_and_foreign_pass() {
        let mut md = table_metadata("frames");
        assert!(check_version("f", &md).is_ok());
        md.insert(META_VERSION.into(), "1.7".into());
        assert!(check_version("f", &md).is_ok());
        md.insert(META_VERSION.into(), "2.0".into());
        let err = check_version("part-x.parquet", &md)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("part-x.parquet") && err.contains("2.0"),
            "{err}"
        );
        assert!(check_version("f", &HashMap::new()).is_ok());
    }
}
