//! `flowret bench flow-storage`: bytes per frame of the flows table under each encoding that
//! makes sense for it, measured on a root whose flows were stored whole (`flowret flow
//! --store-pool 1 --precision f32`), each written as the flow stage writes its files (the same
//! key columns, row groups and zstd level), with the error each encoding adds.
//!
//! The error of a variant is measured against the exact block means on its own grid (pooling
//! chooses a resolution; the number format and encoding are what can lose information), in
//! pixels of the estimation resolution. The pooled grid's loss against the whole field is
//! reported apart (`pool_rms_px`): what a consumer reading the coarser grid no longer sees.

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, FixedSizeListArray, Float16Array, Float32Array, Int16Array};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use parquet::file::properties::WriterProperties;
use serde::Serialize;

use super::{failed, BenchError};
use crate::flow::pool::pool_fields;
use crate::schema::META_FLOW;
use crate::store::parquet::{
    writer_properties, writer_properties_byte_stream_split, ParquetInput, TableWriter,
};
use crate::store::{layout, Root};

/// Steps per pixel of the fixed-point variant: 1/64 px, so the rounding error is at most
/// 1/128 px, the order of f16's step near 16 px of motion, over +-512 px (i16's range).
const FIXED_POINT_STEPS_PER_PX: f32 = 64.0;

/// Options of the flow-storage measurement.
#[derive(Debug, Clone)]
pub struct FlowStorageOptions {
    /// Root with a flows table stored whole in f32.
    pub root: String,
    /// Dataset of the flows table (default: every dataset, each measured on its own).
    pub datasets: Vec<String>,
    /// Where the variants are written (emptied first).
    pub scratch: std::path::PathBuf,
}

/// One encoding of one dataset's flows.
#[derive(Debug, Clone, Serialize)]
pub struct FlowStorageRow {
    pub dataset: String,
    /// What the variant stores: `grid WxH, item, encoding`.
    pub variant: String,
    pub stored_width: u32,
    pub stored_height: u32,
    /// `f32`, `f16`, `i16/64` (fixed point, 1/64 px) or `none` (the summary columns only).
    pub item: String,
    /// `plain` or `byte_stream_split` (both zstd level 3).
    pub encoding: String,
    pub frames: u64,
    pub bytes: u64,
    pub bytes_per_frame: f64,
    /// Largest absolute error the number format adds, px.
    pub max_error_px: f64,
    /// Root mean square of that error, px.
    pub rms_error_px: f64,
    /// Root mean square difference between the pooled grid (upsampled by repetition) and the
    /// whole field, px.
    pub pool_rms_px: f64,
}

/// The measurement's table.
#[derive(Debug, Clone, Serialize)]
pub struct FlowStorageReport {
    pub root: String,
    pub rows: Vec<FlowStorageRow>,
}

#[derive(Clone, Copy, PartialEq)]
enum Item {
    F32,
    F16,
    Fixed16,
    None,
}

struct Variant {
    pool: usize,
    item: Item,
    split: bool,
}

/// The variants measured: the whole field and the VAE's and policy's grids, in each number
/// format, plain and byte-split; and the summary columns alone.
fn variants() -> Vec<Variant> {
    let mut v = Vec::new();
    for pool in [1, 2, 4] {
        for item in [Item::F32, Item::F16, Item::Fixed16] {
            for split in [false, true] {
                v.push(Variant { pool, item, split });
            }
        }
    }
    v.push(Variant {
        pool: 1,
        item: Item::None,
        split: false,
    });
    v
}

/// One dataset's flows, read whole.
struct DatasetFlows {
    /// Each source file's batches (their key and summary columns and f32 field).
    batches: Vec<RecordBatch>,
    width: usize,
    height: usize,
    frames: u64,
}

fn read_dataset(root: &Root, dataset: &str) -> Result<DatasetFlows, BenchError> {
    let prefix = format!("{}/dataset={dataset}/", layout::FLOWS);
    let files: Vec<_> = root
        .list(layout::FLOWS)
        .map_err(|e| failed(e.to_string()))?
        .into_iter()
        .filter(|o| o.rel.starts_with(&prefix) && o.rel.ends_with(".parquet"))
        .filter(|o| {
            !o.rel
                .rsplit('/')
                .next()
                .is_some_and(|name| name.starts_with('.'))
        })
        .collect();
    if files.is_empty() {
        return Err(failed(format!(
            "{}: no flows for dataset {dataset:?}",
            root.display()
        )));
    }
    let (mut batches, mut size, mut frames) = (Vec::new(), None, 0u64);
    for f in files {
        let display = format!("{}/{}", root.display().trim_end_matches('/'), f.rel);
        let builder = ParquetInput::reader(root, &f.rel, &display).map_err(failed)?;
        let config: serde_json::Value = builder
            .schema()
            .metadata()
            .get(META_FLOW)
            .and_then(|m| serde_json::from_str(m).ok())
            .ok_or_else(|| failed(format!("{display}: no {META_FLOW} metadata")))?;
        let (w, h) = (
            config["width"].as_u64().unwrap_or(0) as usize,
            config["height"].as_u64().unwrap_or(0) as usize,
        );
        let pooled = config["store_pool"].as_u64().unwrap_or(1) != 1;
        if pooled || config["precision"] != "f32" {
            return Err(failed(format!(
                "{display}: flows must be stored whole in f32 to be re-encoded (run `flowret flow --store-pool 1 --precision f32`); this file has {config}"
            )));
        }
        if *size.get_or_insert((w, h)) != (w, h) {
            return Err(failed(format!(
                "{display}: {w}x{h} flows beside flows of another size"
            )));
        }
        let reader = builder
            .build()
            .map_err(|e| failed(format!("{display}: {e}")))?;
        for b in reader {
            let b = b.map_err(|e| failed(format!("{display}: {e}")))?;
            frames += b.num_rows() as u64;
            batches.push(b);
        }
    }
    let (width, height) = size.unwrap_or((0, 0));
    Ok(DatasetFlows {
        batches,
        width,
        height,
        frames,
    })
}

fn field_values(batch: &RecordBatch) -> Result<Vec<f32>, BenchError> {
    let list = batch
        .column_by_name("flow")
        .and_then(|c| c.as_any().downcast_ref::<FixedSizeListArray>())
        .ok_or_else(|| failed("flows batch without a fixed-size flow column"))?;
    let values = list
        .values()
        .as_any()
        .downcast_ref::<Float32Array>()
        .ok_or_else(|| failed("flow values are not f32"))?;
    let len = list.value_length() as usize;
    Ok(values.values()[list.offset() * len..(list.offset() + list.len()) * len].to_vec())
}

/// Root mean square difference between each field and its pooled grid repeated back up.
fn pool_rms(raw: &[f32], pooled: &[f32], n: usize, h: usize, w: usize, pool: usize) -> (f64, u64) {
    if pool == 1 {
        return (0.0, 0);
    }
    let (ph, pw) = (h / pool, w / pool);
    let mut se = 0.0f64;
    for i in 0..n {
        let (f, p) = (&raw[i * 2 * h * w..], &pooled[i * 2 * ph * pw..]);
        for y in 0..ph * pool {
            for x in 0..pw * pool {
                for c in 0..2 {
                    let d = f[2 * (y * w + x) + c] - p[2 * ((y / pool) * pw + x / pool) + c];
                    se += (d as f64) * (d as f64);
                }
            }
        }
    }
    (se, (n * ph * pool * pw * pool * 2) as u64)
}

fn measure(
    dataset: &str,
    flows: &DatasetFlows,
    v: &Variant,
    scratch: &Root,
) -> Result<FlowStorageRow, BenchError> {
    let (w, h) = (flows.width / v.pool, flows.height / v.pool);
    let item_type = match v.item {
        Item::F32 => DataType::Float32,
        Item::F16 => DataType::Float16,
        Item::Fixed16 => DataType::Int16,
        Item::None => DataType::Float32,
    };
    let source = flows.batches[0].schema();
    let item_field = Arc::new(Field::new_list_field(item_type.clone(), true));
    let fields: Vec<Field> = source
        .fields()
        .iter()
        .filter(|f| v.item != Item::None || f.name() != "flow")
        .map(|f| match f.name().as_str() {
            "flow" => Field::new(
                "flow",
                DataType::FixedSizeList(item_field.clone(), (2 * w * h) as i32),
                false,
            ),
            _ => f.as_ref().clone(),
        })
        .collect();
    let schema = Arc::new(Schema::new_with_metadata(fields, source.metadata().clone()));
    let props: WriterProperties = if v.split {
        writer_properties_byte_stream_split(&schema, &["flow"])
    } else {
        writer_properties(&schema)
    };
    let encoding = if v.split {
        "byte_stream_split"
    } else {
        "plain"
    };
    let item = match v.item {
        Item::F32 => "f32",
        Item::F16 => "f16",
        Item::Fixed16 => "i16/64",
        Item::None => "none",
    };
    let rel = format!("{dataset}-{w}x{h}-{item}-{encoding}.parquet").replace('/', "_");
    let mut writer = TableWriter::create_with(scratch, &rel, &schema, props)
        .map_err(|e| failed(e.to_string()))?;
    let (mut max_err, mut se, mut count) = (0.0f64, 0.0f64, 0u64);
    let (mut pool_se, mut pool_count) = (0.0f64, 0u64);
    for b in &flows.batches {
        let n = b.num_rows();
        let mut columns: Vec<ArrayRef> = Vec::new();
        for f in schema.fields() {
            if f.name() != "flow" {
                let c = b
                    .column_by_name(f.name())
                    .ok_or_else(|| failed(format!("flows batch without {}", f.name())))?;
                columns.push(c.clone());
                continue;
            }
            let raw = field_values(b)?;
            let pooled = pool_fields(&raw, n, flows.height, flows.width, v.pool);
            let (pse, pc) = pool_rms(&raw, &pooled, n, flows.height, flows.width, v.pool);
            pool_se += pse;
            pool_count += pc;
            let (values, decoded): (ArrayRef, Vec<f32>) = match v.item {
                Item::F32 | Item::None => {
                    (Arc::new(Float32Array::from(pooled.clone())), pooled.clone())
                }
                Item::F16 => {
                    let h16: Vec<half::f16> =
                        pooled.iter().map(|&x| half::f16::from_f32(x)).collect();
                    let back = h16.iter().map(|x| x.to_f32()).collect();
                    (Arc::new(Float16Array::from(h16)), back)
                }
                Item::Fixed16 => {
                    let q: Vec<i16> = pooled
                        .iter()
                        .map(|&x| {
                            (x * FIXED_POINT_STEPS_PER_PX)
                                .round()
                                .clamp(i16::MIN as f32, i16::MAX as f32)
                                as i16
                        })
                        .collect();
                    let back = q
                        .iter()
                        .map(|&x| x as f32 / FIXED_POINT_STEPS_PER_PX)
                        .collect();
                    (Arc::new(Int16Array::from(q)), back)
                }
            };
            for (a, b) in pooled.iter().zip(&decoded) {
                let d = (a - b).abs() as f64;
                max_err = max_err.max(d);
                se += d * d;
            }
            count += pooled.len() as u64;
            let list =
                FixedSizeListArray::try_new(item_field.clone(), (2 * w * h) as i32, values, None)
                    .map_err(|e| failed(e.to_string()))?;
            columns.push(Arc::new(list));
        }
        let batch =
            RecordBatch::try_new(schema.clone(), columns).map_err(|e| failed(e.to_string()))?;
        writer
            .write_row_group(&batch)
            .map_err(|e| failed(e.to_string()))?;
    }
    let (_, bytes) = writer.commit().map_err(|e| failed(e.to_string()))?;
    let rms = |se: f64, n: u64| if n == 0 { 0.0 } else { (se / n as f64).sqrt() };
    let none = v.item == Item::None;
    Ok(FlowStorageRow {
        dataset: dataset.to_string(),
        variant: if none {
            "summary columns only".into()
        } else {
            format!("{w}x{h} {item} {encoding}")
        },
        stored_width: if none { 0 } else { w as u32 },
        stored_height: if none { 0 } else { h as u32 },
        item: item.into(),
        encoding: encoding.into(),
        frames: flows.frames,
        bytes,
        bytes_per_frame: bytes as f64 / flows.frames.max(1) as f64,
        max_error_px: if none { 0.0 } else { max_err },
        rms_error_px: if none { 0.0 } else { rms(se, count) },
        pool_rms_px: rms(pool_se, pool_count),
    })
}

/// Measures every variant on every chosen dataset.
pub fn run(opts: &FlowStorageOptions) -> Result<FlowStorageReport, BenchError> {
    let root = Root::open(&opts.root).map_err(|e| failed(e.to_string()))?;
    let mut datasets = opts.datasets.clone();
    if datasets.is_empty() {
        let mut found: Vec<String> = root
            .list(layout::FLOWS)
            .map_err(|e| failed(e.to_string()))?
            .iter()
            .filter_map(|o| layout::parse_table_part(layout::FLOWS, &o.rel))
            .map(|(d, _)| d.to_string())
            .collect();
        found.sort();
        found.dedup();
        datasets = found;
    }
    if datasets.is_empty() {
        return Err(failed(format!("{}: no flows table", root.display())));
    }
    let _ = std::fs::remove_dir_all(&opts.scratch);
    std::fs::create_dir_all(&opts.scratch).map_err(|source| BenchError::Io {
        what: opts.scratch.display().to_string(),
        source,
    })?;
    let scratch =
        Root::open(&opts.scratch.display().to_string()).map_err(|e| failed(e.to_string()))?;
    let mut rows = Vec::new();
    for d in &datasets {
        let flows = read_dataset(&root, d)?;
        for v in variants() {
            if flows.width % v.pool != 0 || flows.height % v.pool != 0 {
                continue;
            }
            rows.push(measure(d, &flows, &v, &scratch)?);
        }
    }
    let _ = std::fs::remove_dir_all(&opts.scratch);
    Ok(FlowStorageReport {
        root: root.display().to_string(),
        rows,
    })
}

/// The report as a table.
pub fn format(r: &FlowStorageReport) -> String {
    let mut out = format!(
        "{:<10} {:<34} {:>8} {:>12} {:>10} {:>10} {:>10}\n",
        "dataset", "variant", "frames", "bytes/frame", "max err", "rms err", "pool rms"
    );
    for row in &r.rows {
        out.push_str(&format!(
            "{:<10} {:<34} {:>8} {:>12.0} {:>10.5} {:>10.5} {:>10.4}\n",
            row.dataset,
            row.variant,
            row.frames,
            row.bytes_per_frame,
            row.max_error_px,
            row.rms_error_px,
            row.pool_rms_px
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pool_rms_is_zero_for_constant_blocks_and_counts_every_value() {
        // 2x2 field, one frame, every value 3: the 1x1 pooled grid is exact.
        let raw = vec![3.0f32; 8];
        let pooled = pool_fields(&raw, 1, 2, 2, 2);
        let (se, n) = pool_rms(&raw, &pooled, 1, 2, 2, 2);
        assert_eq!((se, n), (0.0, 8));
        // u = 0, 2, 0, 2: the mean is 1, each value 1 away.
        let raw = vec![0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 2.0, 0.0];
        let pooled = pool_fields(&raw, 1, 2, 2, 2);
        let (se, n) = pool_rms(&raw, &pooled, 1, 2, 2, 2);
        assert_eq!((se, n), (4.0, 8));
    }
}
