//! Vector columns as the kernel reads them: the `f32` values of a `FixedSizeList<Float32, D>`
//! array in place (Arrow's value buffer, no copy), or a copy for the other list layouts SQL can
//! produce (`List<Float32>` after widening, `Float64` elements, `array_agg` of vectors).

use std::borrow::Cow;
use std::path::Path;

use arrow::array::{Array, ArrayRef, AsArray, FixedSizeListArray, RecordBatch};
use arrow::datatypes::{DataType, Float32Type, Float64Type};

/// Errors turning a column into vectors; each names the column (and row where one is at fault).
#[derive(Debug, thiserror::Error)]
pub enum VectorError {
    #[error("{column}: expected a list of floats (e.g. FixedSizeList<Float32, D>), found {found}")]
    NotVectors { column: String, found: DataType },
    #[error("{column}: row {row} is NULL; vectors must not be NULL")]
    NullRow { column: String, row: usize },
    #[error("{column}: row {row} has a NULL element")]
    NullElement { column: String, row: usize },
    #[error("{column}: row {row} has {len} elements but earlier rows have {dim}")]
    Ragged {
        column: String,
        row: usize,
        len: usize,
        dim: usize,
    },
    #[error("{path}: {problem}")]
    File { path: String, problem: String },
}

/// Row-major `f32` vectors: borrowed from an Arrow buffer when its layout allows, else owned.
#[derive(Debug, Clone)]
pub struct Vectors<'a> {
    pub values: Cow<'a, [f32]>,
    pub dim: usize,
    pub rows: usize,
}

/// The vectors of a list column. `NULL` rows are refused (a NULL embedding is a bug upstream,
/// not a vector to ignore silently).
pub fn vectors<'a>(column: &str, array: &'a dyn Array) -> Result<Vectors<'a>, VectorError> {
    if let Some(row) = (0..array.len()).find(|&i| array.is_null(i)) {
        return Err(VectorError::NullRow {
            column: column.into(),
            row,
        });
    }
    match array.data_type() {
        DataType::FixedSizeList(f, d) if *f.data_type() == DataType::Float32 => {
            let fsl: &FixedSizeListArray = array.as_fixed_size_list();
            let dim = *d as usize;
            let child = fsl.values().as_primitive::<Float32Type>();
            let start = fsl.offset() * dim;
            let len = fsl.len() * dim;
            if child.null_count() > 0 {
                if let Some(i) = (start..start + len).find(|&i| child.is_null(i)) {
                    return Err(VectorError::NullElement {
                        column: column.into(),
                        row: (i - start) / dim.max(1),
                    });
                }
            }
            Ok(Vectors {
                values: Cow::Borrowed(&child.values()[start..start + len]),
                dim,
                rows: fsl.len(),
            })
        }
        _ => copied(column, array),
    }
}

/// Any list of Float32 / Float64 rows, copied (each row must have the same length).
fn copied<'a>(column: &str, array: &dyn Array) -> Result<Vectors<'a>, VectorError> {
    let not = || VectorError::NotVectors {
        column: column.into(),
        found: array.data_type().clone(),
    };
    let rows: Vec<ArrayRef> = match array.data_type() {
        DataType::FixedSizeList(..) => {
            let a = array.as_fixed_size_list();
            (0..a.len()).map(|i| a.value(i)).collect()
        }
        DataType::List(_) => {
            let a = array.as_list::<i32>();
            (0..a.len()).map(|i| a.value(i)).collect()
        }
        DataType::LargeList(_) => {
            let a = array.as_list::<i64>();
            (0..a.len()).map(|i| a.value(i)).collect()
        }
        _ => return Err(not()),
    };
    let mut values = Vec::new();
    let mut dim = None;
    for (row, r) in rows.iter().enumerate() {
        if r.null_count() > 0 {
            return Err(VectorError::NullElement {
                column: column.into(),
                row,
            });
        }
        match r.data_type() {
            DataType::Float32 => values.extend_from_slice(r.as_primitive::<Float32Type>().values()),
            DataType::Float64 => values.extend(
                r.as_primitive::<Float64Type>()
                    .values()
                    .iter()
                    .map(|&v| v as f32),
            ),
            _ => return Err(not()),
        }
        match dim {
            None => dim = Some(r.len()),
            Some(d) if d != r.len() => {
                return Err(VectorError::Ragged {
                    column: column.into(),
                    row,
                    len: r.len(),
                    dim: d,
                })
            }
            _ => {}
        }
    }
    let dim = dim.unwrap_or(match array.data_type() {
        DataType::FixedSizeList(_, d) => *d as usize,
        _ => 0,
    });
    Ok(Vectors {
        rows: rows.len(),
        values: Cow::Owned(values),
        dim,
    })
}

/// Reads `column` of every Parquet file at `path` (a file, or a folder read recursively in
/// name order, as a Hive-partitioned table) as vectors, in file and row order.
pub fn read_parquet(path: &Path, column: &str) -> Result<(Vec<f32>, usize), VectorError> {
    let files = if path.is_dir() {
        crate::store::local_files(path)
            .into_iter()
            .filter(|p| p.extension().is_some_and(|e| e == "parquet"))
            .collect()
    } else {
        vec![path.to_path_buf()]
    };
    let mut values = Vec::new();
    let mut dim = None;
    for file in files {
        let display = file.display().to_string();
        let err = |problem: String| VectorError::File {
            path: display.clone(),
            problem,
        };
        let f = std::fs::File::open(&file).map_err(|e| err(e.to_string()))?;
        let builder =
            crate::store::parquet::reader_builder(crate::store::parquet::ParquetInput::File(f))
                .map_err(|e| err(format!("not a readable Parquet file: {e}")))?;
        let index = builder
            .schema()
            .index_of(column)
            .map_err(|_| err(format!("no column {column:?}")))?;
        let mask = parquet::arrow::ProjectionMask::roots(builder.parquet_schema(), [index]);
        let reader = builder
            .with_projection(mask)
            .build()
            .map_err(|e| err(e.to_string()))?;
        for batch in reader {
            let batch: RecordBatch = batch.map_err(|e| err(e.to_string()))?;
            let v = vectors(column, batch.column(0).as_ref()).map_err(|e| err(e.to_string()))?;
            match dim {
                None => dim = Some(v.dim),
                Some(d) if d != v.dim => {
                    return Err(err(format!(
                        "column {column:?} has {} elements per row but earlier files have {d}",
                        v.dim
                    )))
                }
                _ => {}
            }
            values.extend_from_slice(&v.values);
        }
    }
    let dim = dim.ok_or_else(|| VectorError::File {
        path: path.display().to_string(),
        problem: "no Parquet rows".into(),
    })?;
    Ok((values, dim))
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float32Array, ListArray};
    use arrow::datatypes::Field;
    use std::sync::Arc;

    #[test]
    fn fixed_size_lists_are_read_in_place_and_lists_copied() {
        let child = Float32Array::from((0..12).map(|v| v as f32).collect::<Vec<_>>());
        let fsl = FixedSizeListArray::new(
            Arc::new(Field::new_list_field(DataType::Float32, true)),
            3,
            Arc::new(child),
            None,
        );
        let sliced = fsl.slice(1, 2);
        let v = vectors("z", &sliced).unwrap();
        assert!(matches!(v.values, Cow::Borrowed(_)));
        assert_eq!(&*v.values, &[3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
        let list = ListArray::from_iter_primitive::<Float32Type, _, _>(vec![
            Some(vec![Some(1.0), Some(2.0)]),
            Some(vec![Some(3.0), Some(4.0)]),
        ]);
        let v = vectors("z", &list).unwrap();
        assert_eq!(
            (v.dim, v.rows, &*v.values),
            (2, 2, &[1.0, 2.0, 3.0, 4.0][..])
        );
        let ragged = ListArray::from_iter_primitive::<Float32Type, _, _>(vec![
            Some(vec![Some(1.0), Some(2.0)]),
            Some(vec![Some(3.0)]),
        ]);
        assert!(vectors("z", &ragged)
            .unwrap_err()
            .to_string()
            .contains("row 1 has 1 elements"));
        let nulls =
            ListArray::from_iter_primitive::<Float32Type, _, _>(vec![Some(vec![Some(1.0)]), None]);
        assert!(vectors("z", &nulls)
            .unwrap_err()
            .to_string()
            .contains("row 1 is NULL"));
    }
}
