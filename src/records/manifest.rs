//! A retrieval run's manifest (`retrievals/<run>/manifest.parquet`, `schemas/manifest.md`) as
//! its readers need it: one typed row per transition. Below the stages, so the policy's samples
//! and the LeRobot export read the one file through one reader with one error policy.

use arrow::array::{Array, AsArray, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Float32Type, Float64Type, UInt64Type};
use serde::{Deserialize, Serialize};

use crate::store::parquet::ParquetInput;
use crate::store::{layout, ObjectInfo, Root, StoreError};

/// Rows read per batch.
const READ_BATCH_ROWS: usize = 8192;

/// Errors reading a manifest; each names the file (and the row where one is at fault).
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(
        "{root}: no retrieval run {run:?} (runs: {available:?}); run `flowret retrieve` first"
    )]
    NoRun {
        root: String,
        run: String,
        available: Vec<String>,
    },
    /// The file is not a manifest flowret can use; the message names the file and the row.
    #[error("{0}")]
    Bad(String),
}

/// A manifest row's role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// A frame of the target demos.
    Target,
    /// A prior frame the retrieval kept.
    Retrieved,
}

impl Role {
    /// The name in the manifest (and in paths and exported columns).
    pub fn name(self) -> &'static str {
        match self {
            Role::Target => "target",
            Role::Retrieved => "retrieved",
        }
    }
}

/// One transition of the manifest: the frame key, its window and what the retrieval said of it.
#[derive(Debug, Clone, PartialEq)]
pub struct ManifestRow {
    pub role: Role,
    pub dataset: String,
    pub split: String,
    pub episode_id: String,
    pub step: u32,
    /// The transition's last step (`step + k_effective`).
    pub window_end: u32,
    /// Retrieved rows: the distance to the nearest target frame.
    pub distance: Option<f32>,
    /// Retrieved rows: 1 = nearest.
    pub rank: Option<u64>,
    /// The sampling weight (1 where a schema 1.0 file has no `weight` column, or the row's is
    /// NULL); always finite and at least 0.
    pub weight: f64,
}

/// A manifest file read whole, rows in the file's order (targets first, then by rank).
#[derive(Debug, Clone)]
pub struct ManifestFile {
    pub run: String,
    /// The method label of the first row (`""` for a file without rows).
    pub method: String,
    pub info: ObjectInfo,
    /// The file as the user sees it, for messages.
    pub display: String,
    pub rows: Vec<ManifestRow>,
}

/// Reads `retrievals/<run>/manifest.parquet`; a missing run is [`ManifestError::NoRun`] listing
/// the runs there are.
pub fn read(root: &Root, run: &str) -> Result<ManifestFile, ManifestError> {
    let rel = crate::records::retrieval::manifest_path(run);
    let listed = root.list(layout::RETRIEVALS)?;
    let Some(info) = listed.iter().find(|o| o.rel == rel).cloned() else {
        let mut available: Vec<String> = listed
            .iter()
            .filter_map(|o| {
                o.rel
                    .strip_prefix(&format!("{}/", layout::RETRIEVALS))?
                    .strip_suffix("/manifest.parquet")
                    .map(str::to_string)
            })
            .collect();
        available.sort();
        return Err(ManifestError::NoRun {
            root: root.display().to_string(),
            run: run.to_string(),
            available,
        });
    };
    let display = format!("{}/{}", root.display().trim_end_matches('/'), info.rel);
    let bad = |m: String| ManifestError::Bad(format!("{display}: {m}"));
    let builder = ParquetInput::reader(root, &info.rel, &display).map_err(ManifestError::Bad)?;
    let schema = builder.schema().clone();
    // `weight` came with schema 1.1: older manifests weigh every row 1.
    let mut columns = vec![
        "method",
        "role",
        "dataset",
        "split",
        "episode_id",
        "step",
        "window_end",
        "distance",
        "rank",
    ];
    if schema.field_with_name("weight").is_ok() {
        columns.push("weight");
    }
    let mut roots = Vec::with_capacity(columns.len());
    for c in &columns {
        roots.push(
            schema
                .index_of(c)
                .map_err(|_| bad(format!("no column {c:?}")))?,
        );
    }
    let mask = parquet::arrow::ProjectionMask::roots(builder.parquet_schema(), roots);
    let reader = builder
        .with_projection(mask)
        .with_batch_size(READ_BATCH_ROWS)
        .build()
        .map_err(|e| bad(e.to_string()))?;
    let mut rows = Vec::new();
    let mut method = String::new();
    for b in reader {
        let b = b.map_err(|e| bad(e.to_string()))?;
        let text = |name: &str| -> Result<StringArray, ManifestError> {
            let c = b
                .column_by_name(name)
                .ok_or_else(|| bad(format!("no column {name:?}")))?;
            let c = arrow::compute::cast(c, &DataType::Utf8)
                .map_err(|e| bad(format!("{name}: {e}")))?;
            Ok(c.as_string::<i32>().clone())
        };
        let number = |name: &str, to: &DataType| -> Result<arrow::array::ArrayRef, ManifestError> {
            let c = b
                .column_by_name(name)
                .ok_or_else(|| bad(format!("no column {name:?}")))?;
            arrow::compute::cast(c, to).map_err(|e| bad(format!("{name}: {e}")))
        };
        let (m, role, dataset, split, ep) = (
            text("method")?,
            text("role")?,
            text("dataset")?,
            text("split")?,
            text("episode_id")?,
        );
        let u32_column = |name: &str| -> Result<UInt32Array, ManifestError> {
            b.column_by_name(name)
                .and_then(|c| c.as_any().downcast_ref::<UInt32Array>())
                .cloned()
                .ok_or_else(|| bad(format!("no u32 column {name:?}")))
        };
        let (step, window_end) = (u32_column("step")?, u32_column("window_end")?);
        let distance = number("distance", &DataType::Float32)?;
        let distance = distance.as_primitive::<Float32Type>();
        let rank = number("rank", &DataType::UInt64)?;
        let rank = rank.as_primitive::<UInt64Type>();
        let weight = match b.column_by_name("weight") {
            Some(_) => Some(number("weight", &DataType::Float64)?),
            None => None,
        };
        let weight = weight.as_ref().map(|w| w.as_primitive::<Float64Type>());
        let first = rows.len();
        for i in 0..b.num_rows() {
            let at = first + i;
            let null = |what: &str| bad(format!("row {at}: {what} is NULL"));
            if [&m, &role, &dataset, &split, &ep]
                .iter()
                .any(|c| c.is_null(i))
                || step.is_null(i)
                || window_end.is_null(i)
            {
                return Err(null("a key column"));
            }
            let r = match role.value(i) {
                "target" => Role::Target,
                "retrieved" => Role::Retrieved,
                other => {
                    return Err(bad(format!(
                        "row {at}: role {other:?} is neither target nor retrieved"
                    )))
                }
            };
            if method.is_empty() {
                method = m.value(i).to_string();
            }
            let w = match weight {
                Some(w) if w.is_valid(i) => w.value(i),
                _ => 1.0,
            };
            if !(w.is_finite() && w >= 0.0) {
                return Err(bad(format!(
                    "row {at}: weight {w} is not a finite number >= 0"
                )));
            }
            rows.push(ManifestRow {
                role: r,
                dataset: dataset.value(i).to_string(),
                split: split.value(i).to_string(),
                episode_id: ep.value(i).to_string(),
                step: step.value(i),
                window_end: window_end.value(i),
                distance: distance.is_valid(i).then(|| distance.value(i)),
                rank: rank.is_valid(i).then(|| rank.value(i)),
                weight: w,
            });
        }
    }
    Ok(ManifestFile {
        run: run.to_string(),
        method,
        info,
        display,
        rows,
    })
}
