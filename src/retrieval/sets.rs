//! Vector-set arguments of the SQL functions: a list of vectors passed as one value (an
//! uncorrelated scalar subquery such as `(SELECT array_agg(z) FROM target_frames)`), checked,
//! and packed for the kernel once per query.

use std::sync::{Arc, Mutex};

use arrow::array::{Array, ArrayRef, AsArray};
use arrow::datatypes::DataType;
use datafusion::common::{exec_err, Result};
use datafusion::logical_expr::ColumnarValue;

use super::kernel::TargetSet;
use super::vectors;

/// An execution error naming the SQL function it comes from.
pub(super) fn df_err(
    function: &str,
    e: impl std::fmt::Display,
) -> datafusion::error::DataFusionError {
    datafusion::error::DataFusionError::Execution(format!("{function}: {e}"))
}

/// A vector's type: a list of floats.
pub(super) fn is_vector_type(t: &DataType) -> bool {
    match t {
        DataType::FixedSizeList(f, _) | DataType::List(f) | DataType::LargeList(f) => {
            matches!(f.data_type(), DataType::Float32 | DataType::Float64)
        }
        _ => false,
    }
}

/// A vector set's type: a list whose items are vectors.
pub(super) fn is_vector_set_type(t: &DataType) -> bool {
    match t {
        DataType::FixedSizeList(f, _) | DataType::List(f) | DataType::LargeList(f) => {
            is_vector_type(f.data_type())
        }
        _ => false,
    }
}

/// Sets a function keeps packed: one per set argument of a statement that calls it more than
/// once (the density ratio reads the target and the reference set in one statement).
const CACHED_SETS: usize = 4;

/// The vector sets a function packed last, each with the array it came from (kept alive so
/// its address identifies it): a scalar subquery's value is the same array for every batch, so
/// each set is packed once per query.
#[derive(Debug, Default)]
pub(super) struct SetCache(Mutex<Vec<(ArrayRef, Arc<TargetSet>)>>);

impl SetCache {
    /// `set` (a one-row list array whose value is the vector set) packed, from the cache when
    /// it is one of the arrays packed last.
    pub(super) fn packed(&self, function: &str, set: &ArrayRef) -> Result<Arc<TargetSet>> {
        let mut cache = self
            .0
            .lock()
            .map_err(|_| df_err(function, "cache poisoned"))?;
        if let Some((_, t)) = cache.iter().find(|(a, _)| Arc::ptr_eq(a, set)) {
            return Ok(t.clone());
        }
        let inner = set_values(function, set)?;
        let v = vectors::vectors("targets", inner.as_ref()).map_err(|e| df_err(function, e))?;
        let packed = Arc::new(TargetSet::new(&v.values, v.dim).map_err(|e| df_err(function, e))?);
        if cache.len() == CACHED_SETS {
            cache.remove(0);
        }
        cache.push((set.clone(), packed.clone()));
        Ok(packed)
    }
}

/// Row `i`'s items of a list column of any list layout; `None` when the column is no list.
pub(super) fn list_row(column: &ArrayRef, i: usize) -> Option<ArrayRef> {
    Some(match column.data_type() {
        DataType::List(_) => column.as_list::<i32>().value(i),
        DataType::LargeList(_) => column.as_list::<i64>().value(i),
        DataType::FixedSizeList(..) => column.as_fixed_size_list().value(i),
        _ => return None,
    })
}

/// The vectors of a one-row list array whose value is a vector set.
pub(super) fn set_values(function: &str, set: &ArrayRef) -> Result<ArrayRef> {
    match list_row(set, 0) {
        Some(values) => Ok(values),
        None => exec_err!(
            "{function}: the set must be a list of vectors, got {}",
            set.data_type()
        ),
    }
}

/// A vector-set argument as one row: a scalar (a scalar subquery's value), or an array that
/// repeats one set on every row (e.g. after a cross join), of which the first row is taken.
/// `None` for an empty batch.
pub(super) fn set_argument(function: &str, arg: &ColumnarValue) -> Result<Option<ArrayRef>> {
    match arg {
        ColumnarValue::Scalar(s) if s.is_null() => {
            exec_err!("{function}: the vector set is NULL (an empty query?)")
        }
        ColumnarValue::Scalar(s) => Ok(Some(s.to_array()?)),
        ColumnarValue::Array(a) => {
            if a.is_empty() {
                return Ok(None);
            }
            let first = a.slice(0, 1);
            if a.len() > 1 && a.slice(1, 1).as_ref() != first.as_ref() {
                return exec_err!(
                    "{function}: the vector set must be the same for every row (a scalar subquery)"
                );
            }
            Ok(Some(first))
        }
    }
}
