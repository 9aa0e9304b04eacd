//! The SQL function of sub-trajectory retrieval ([`super::dtw`]), registered by
//! [`super::udf::register`] with the rest:
//!
//! - `best_dtw_window(steps, series, queries)`: per row (a prior episode: its frames' steps and
//!   vectors, as `array_agg(step)` and `array_agg(z)` of one group give them, in any order but
//!   the same one), each query sequence of `queries` (one list of vector lists for the whole
//!   statement, e.g. `(SELECT array_agg(zs ORDER BY target) FROM segments)`) is matched inside
//!   the episode's vectors in step order by subsequence DTW, and every frame gets the best match
//!   whose window holds it. Returns a list aligned with `steps` (element `i` is frame `i`'s): a
//!   struct of `cost` (the window's accumulated distance per query vector, REAL) and `query`
//!   (the 0-based position of its query in `queries`, INT UNSIGNED), both NULL for a frame no
//!   window holds. Equal costs go to the earlier query. NULL when `steps` is NULL or empty.
//!
//! An episode is one row, so the work streams episode by episode and its result is one row per
//! frame after `unnest`: no table of (episode, query) pairs, no join back to the frames.

use std::hash::{Hash, Hasher};
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, Float32Builder, ListArray, StructArray, UInt32Builder,
};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, Fields, Int64Type};
use datafusion::common::{exec_err, plan_err, Result};
use datafusion::logical_expr::{
    ColumnarValue, ScalarFunctionArgs, ScalarUDF, ScalarUDFImpl, Signature, Volatility,
};
use datafusion::prelude::SessionContext;
use rayon::prelude::*;

use super::dtw;
use super::sets::{df_err, is_vector_set_type, list_row, set_argument, set_values};
use super::vectors;

const BEST_DTW_WINDOW: &str = "best_dtw_window";

/// Registers `best_dtw_window` in `ctx`, the rows of a batch matched on `pool` (`None`: the
/// caller's rayon pool).
pub fn register(ctx: &SessionContext, pool: Option<Arc<rayon::ThreadPool>>) {
    ctx.register_udf(ScalarUDF::new_from_impl(BestDtwWindow {
        signature: Signature::any(3, Volatility::Immutable),
        pool,
    }));
}

#[derive(Debug)]
struct BestDtwWindow {
    signature: Signature,
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl PartialEq for BestDtwWindow {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}
impl Eq for BestDtwWindow {}
impl Hash for BestDtwWindow {
    fn hash<H: Hasher>(&self, state: &mut H) {
        BEST_DTW_WINDOW.hash(state)
    }
}

fn cover_fields() -> Fields {
    Fields::from(vec![
        Field::new("cost", DataType::Float32, true),
        Field::new("query", DataType::UInt32, true),
    ])
}

fn list_value(column: &ArrayRef, i: usize, side: &str) -> Result<Option<ArrayRef>> {
    if column.is_null(i) {
        return Ok(None);
    }
    match list_row(column, i) {
        Some(items) => Ok(Some(items)),
        None => exec_err!(
            "{BEST_DTW_WINDOW}: {side} must be a list, got {}",
            column.data_type()
        ),
    }
}

/// The query sequences: the vectors of each, flattened, with their common dimension.
fn queries(arg: &ColumnarValue) -> Result<Option<(Vec<Vec<f32>>, usize)>> {
    let Some(set) = set_argument(BEST_DTW_WINDOW, arg)? else {
        return Ok(None);
    };
    let lists = set_values(BEST_DTW_WINDOW, &set)?;
    let mut out = Vec::with_capacity(lists.len());
    let mut dim = 0;
    for q in 0..lists.len() {
        let Some(value) = list_value(&lists, q, "queries")? else {
            return exec_err!("{BEST_DTW_WINDOW}: query {q} is NULL");
        };
        let v =
            vectors::vectors("queries", value.as_ref()).map_err(|e| df_err(BEST_DTW_WINDOW, e))?;
        if q > 0 && v.dim != dim && v.rows > 0 {
            return exec_err!(
                "{BEST_DTW_WINDOW}: query {q} has vectors of {} elements, query 0 of {dim}",
                v.dim
            );
        }
        dim = v.dim;
        out.push(v.values.into_owned());
    }
    Ok(Some((out, dim)))
}

/// One episode's frames covered: for each frame (in the order given), the best window's cost
/// and query.
fn cover(
    steps: &[i64],
    series: &[f32],
    dim: usize,
    queries: &[Vec<f32>],
) -> Vec<Option<(f32, u32)>> {
    let n = steps.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by_key(|&i| steps[i]);
    let sorted: Vec<f32> = order
        .iter()
        .flat_map(|&i| &series[i * dim..(i + 1) * dim])
        .copied()
        .collect();
    let mut best: Vec<Option<(f32, u32)>> = vec![None; n];
    for (q, query) in queries.iter().enumerate() {
        let Some(m) = dtw::subsequence(query, &sorted, dim) else {
            continue;
        };
        for &frame in &order[m.start..=m.end] {
            // Queries come in order, so a strictly smaller cost is needed to displace an
            // earlier query's match.
            if best[frame].is_none_or(|(c, _)| m.cost < c) {
                best[frame] = Some((m.cost, q as u32));
            }
        }
    }
    best
}

impl ScalarUDFImpl for BestDtwWindow {
    fn name(&self) -> &str {
        BEST_DTW_WINDOW
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, arg_types: &[DataType]) -> Result<DataType> {
        let usage = "best_dtw_window(steps, series, queries)";
        let is_list_of = |t: &DataType, item: &dyn Fn(&DataType) -> bool| match t {
            DataType::List(f) | DataType::LargeList(f) | DataType::FixedSizeList(f, _) => {
                item(f.data_type())
            }
            _ => false,
        };
        if !is_list_of(&arg_types[0], &|t| t.is_integer()) {
            return plan_err!(
                "{usage}: steps must be a list of integers such as array_agg(step), got {}",
                arg_types[0]
            );
        }
        if !is_vector_set_type(&arg_types[1]) {
            return plan_err!(
                "{usage}: series must be a list of vectors such as array_agg(z), got {}",
                arg_types[1]
            );
        }
        if !is_list_of(&arg_types[2], &is_vector_set_type) {
            return plan_err!("{usage}: queries must be a list of vector lists such as (SELECT array_agg(zs) FROM segments), got {}", arg_types[2]);
        }
        Ok(DataType::List(Arc::new(Field::new(
            "item",
            DataType::Struct(cover_fields()),
            true,
        ))))
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> Result<ColumnarValue> {
        let n = args.number_rows;
        let steps = args.args[0].to_array(n)?;
        let series = args.args[1].to_array(n)?;
        let queries = queries(&args.args[2])?;
        let one = |i: usize| -> Result<Option<Vec<Option<(f32, u32)>>>> {
            let (Some(s), Some(z)) = (
                list_value(&steps, i, "steps")?,
                list_value(&series, i, "series")?,
            ) else {
                return Ok(None);
            };
            if s.is_empty() {
                return Ok(None);
            }
            let s = arrow::compute::cast(&s, &DataType::Int64)?;
            let s = s.as_primitive::<Int64Type>();
            if s.null_count() > 0 {
                return exec_err!("{BEST_DTW_WINDOW}: row {i}: a step is NULL");
            }
            let v =
                vectors::vectors("series", z.as_ref()).map_err(|e| df_err(BEST_DTW_WINDOW, e))?;
            if v.rows != s.len() {
                return exec_err!(
                    "{BEST_DTW_WINDOW}: row {i}: {} steps but {} vectors",
                    s.len(),
                    v.rows
                );
            }
            let Some((queries, dim)) = &queries else {
                return Ok(Some(vec![None; s.len()]));
            };
            if !queries.is_empty() && *dim != v.dim {
                return exec_err!(
                    "{BEST_DTW_WINDOW}: row {i}: the series' vectors have {} elements, the queries' {dim}",
                    v.dim
                );
            }
            Ok(Some(cover(s.values(), &v.values, v.dim, queries)))
        };
        let run = || (0..n).into_par_iter().map(one).collect::<Result<Vec<_>>>();
        let rows = match &self.pool {
            Some(pool) => pool.install(run),
            None => run(),
        }?;
        let total: usize = rows.iter().flatten().map(Vec::len).sum();
        let (mut cost, mut query) = (
            Float32Builder::with_capacity(total),
            UInt32Builder::with_capacity(total),
        );
        for frame in rows.iter().flatten().flatten() {
            match frame {
                Some((c, q)) => {
                    cost.append_value(*c);
                    query.append_value(*q);
                }
                None => {
                    cost.append_null();
                    query.append_null();
                }
            }
        }
        let items = StructArray::try_new(
            cover_fields(),
            vec![
                Arc::new(cost.finish()) as ArrayRef,
                Arc::new(query.finish()),
            ],
            None,
        )?;
        let offsets =
            OffsetBuffer::from_lengths(rows.iter().map(|r| r.as_ref().map_or(0, Vec::len)));
        let nulls =
            arrow::buffer::NullBuffer::from(rows.iter().map(Option::is_some).collect::<Vec<_>>());
        Ok(ColumnarValue::Array(Arc::new(ListArray::try_new(
            Arc::new(Field::new("item", DataType::Struct(cover_fields()), true)),
            offsets,
            Arc::new(items),
            Some(nulls),
        )?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_take_the_cheapest_window_that_holds_them_in_the_order_given() {
        // Steps out of order: the series is matched in step order, the answer given back in
        // the order of the input.
        let steps = [3i64, 0, 2, 1, 4];
        // Values by step: 0, 1, 2, 3, 4 (one dimension).
        let series = [3.0f32, 0.0, 2.0, 1.0, 4.0];
        let queries = vec![vec![1.0f32, 2.0], vec![3.0, 4.0], vec![1.0, 2.0]];
        let got = cover(&steps, &series, 1, &queries);
        // Query 0 matches steps 1..=2 exactly, query 1 steps 3..=4; query 2 ties query 0 and
        // loses to the earlier one; step 0 is in no window.
        assert_eq!(
            got,
            vec![
                Some((0.0, 1)),
                None,
                Some((0.0, 0)),
                Some((0.0, 0)),
                Some((0.0, 1))
            ]
        );
    }
}
