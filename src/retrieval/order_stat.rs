//! `kth_smallest(value, k)`: an exact order statistic as a DataFusion aggregate, the k-th
//! smallest of a group's non-NULL values (1 = the smallest), found in linear time
//! (`select_nth_unstable`) instead of a sort.
//!
//! FlowRetrieval's threshold `eta` is the `ceil(delta * N)`-th smallest distance; with it a
//! retrieval ranks only the prior rows at or under `eta` rather than sorting all `N`. The result
//! is NULL when `k` is NULL, below 1 or above the number of values; `k` must be the same for
//! every row of a group (a constant, or a scalar subquery such as `(SELECT ... FROM cut)`).
//! `value` is `Float32` or `Float64` (the result has its type, exactly: values are held as
//! `f64`, which every `f32` converts to and back without rounding); NaN sorts above every
//! number (`f64::total_cmp`).

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, Float64Array, Int64Array, ListArray};
use arrow::buffer::OffsetBuffer;
use arrow::compute::cast;
use arrow::datatypes::{DataType, Field, FieldRef, Float32Type, Float64Type, Int64Type};
use datafusion::common::{exec_err, plan_err, Result, ScalarValue};
use datafusion::logical_expr::function::{AccumulatorArgs, StateFieldsArgs};
use datafusion::logical_expr::utils::format_state_name;
use datafusion::logical_expr::{Accumulator, AggregateUDFImpl, Signature, Volatility};

/// The function's SQL name.
pub const NAME: &str = "kth_smallest";

/// `kth_smallest(value, k)` (see the module docs).
#[derive(Debug, PartialEq, Eq, Hash)]
pub struct KthSmallest {
    signature: Signature,
}

impl Default for KthSmallest {
    fn default() -> Self {
        KthSmallest {
            signature: Signature::any(2, Volatility::Immutable),
        }
    }
}

impl AggregateUDFImpl for KthSmallest {
    fn name(&self) -> &str {
        NAME
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, arg_types: &[DataType]) -> Result<DataType> {
        if !matches!(arg_types[0], DataType::Float32 | DataType::Float64) {
            return plan_err!(
                "{NAME}: the value must be REAL or DOUBLE, got {}",
                arg_types[0]
            );
        }
        if !arg_types[1].is_integer() && !arg_types[1].is_null() {
            return plan_err!("{NAME}: k must be an integer, got {}", arg_types[1]);
        }
        Ok(arg_types[0].clone())
    }

    fn state_fields(&self, args: StateFieldsArgs) -> Result<Vec<FieldRef>> {
        Ok(vec![
            Arc::new(Field::new(
                format_state_name(args.name, "values"),
                DataType::List(Arc::new(Field::new_list_field(DataType::Float64, false))),
                true,
            )),
            Arc::new(Field::new(
                format_state_name(args.name, "k"),
                DataType::Int64,
                true,
            )),
        ])
    }

    fn accumulator(&self, acc_args: AccumulatorArgs) -> Result<Box<dyn Accumulator>> {
        Ok(Box::new(KthSmallestAccumulator {
            output: acc_args.return_field.data_type().clone(),
            values: Vec::new(),
            k: None,
        }))
    }
}

/// One group's values so far and its `k`.
#[derive(Debug)]
struct KthSmallestAccumulator {
    output: DataType,
    values: Vec<f64>,
    k: Option<i64>,
}

impl KthSmallestAccumulator {
    /// Takes `k` from a column of them: every non-NULL one must equal the group's.
    fn merge_k(&mut self, ks: &Int64Array) -> Result<()> {
        for k in ks.iter().flatten() {
            match self.k {
                None => self.k = Some(k),
                Some(seen) if seen != k => {
                    return exec_err!(
                        "{NAME}: k must be the same for every row of a group (got {seen} and {k})"
                    )
                }
                Some(_) => {}
            }
        }
        Ok(())
    }

    fn extend(&mut self, values: &Float64Array) {
        if values.null_count() == 0 {
            self.values.extend_from_slice(values.values());
        } else {
            self.values.extend(values.iter().flatten());
        }
    }
}

impl Accumulator for KthSmallestAccumulator {
    fn update_batch(&mut self, values: &[ArrayRef]) -> Result<()> {
        // The kernel's f32 distances widen straight into the buffer (a cast would first build
        // a second, f64 copy of the batch).
        if let Some(v) = values[0].as_primitive_opt::<Float32Type>() {
            if v.null_count() == 0 {
                self.values.extend(v.values().iter().map(|&x| f64::from(x)));
            } else {
                self.values.extend(v.iter().flatten().map(f64::from));
            }
        } else {
            let v = cast(&values[0], &DataType::Float64)?;
            self.extend(v.as_primitive::<Float64Type>());
        }
        let k = cast(&values[1], &DataType::Int64)?;
        self.merge_k(k.as_primitive::<Int64Type>())
    }

    fn merge_batch(&mut self, states: &[ArrayRef]) -> Result<()> {
        let lists = states[0].as_list::<i32>();
        for v in lists.iter().flatten() {
            self.extend(v.as_primitive::<Float64Type>());
        }
        self.merge_k(states[1].as_primitive::<Int64Type>())
    }

    fn state(&mut self) -> Result<Vec<ScalarValue>> {
        let values = Float64Array::from(std::mem::take(&mut self.values));
        let list = ListArray::new(
            Arc::new(Field::new_list_field(DataType::Float64, false)),
            OffsetBuffer::from_lengths([values.len()]),
            Arc::new(values),
            None,
        );
        Ok(vec![
            ScalarValue::List(Arc::new(list)),
            ScalarValue::Int64(self.k),
        ])
    }

    fn evaluate(&mut self) -> Result<ScalarValue> {
        let n = self.values.len();
        let kth = match self.k {
            Some(k) if k >= 1 && (k as u64) <= n as u64 => {
                let (_, kth, _) = self
                    .values
                    .select_nth_unstable_by((k - 1) as usize, f64::total_cmp);
                Some(*kth)
            }
            _ => None,
        };
        ScalarValue::Float64(kth).cast_to(&self.output)
    }

    fn size(&self) -> usize {
        std::mem::size_of_val(self) + self.values.capacity() * std::mem::size_of::<f64>()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use datafusion::logical_expr::AggregateUDF;
    use datafusion::prelude::SessionContext;

    async fn one(ctx: &SessionContext, sql: &str) -> ScalarValue {
        let batches = ctx.sql(sql).await.unwrap().collect().await.unwrap();
        ScalarValue::try_from_array(batches[0].column(0), 0).unwrap()
    }

    fn context() -> SessionContext {
        let ctx = SessionContext::new_with_config(
            datafusion::prelude::SessionConfig::new().with_target_partitions(3),
        );
        ctx.register_udaf(AggregateUDF::new_from_impl(KthSmallest::default()));
        ctx
    }

    #[tokio::test]
    async fn kth_smallest_matches_a_sort_at_every_k() {
        let ctx = context();
        // 1,000 values with repeats, spread over partitions and batches.
        ctx.sql(
            "CREATE TABLE t AS SELECT CAST((value * 7919) % 613 AS REAL) / 8 AS x \
             FROM generate_series(1, 1000)",
        )
        .await
        .unwrap()
        .collect()
        .await
        .unwrap();
        let mut sorted: Vec<f32> = (1..=1000i64)
            .map(|v| ((v * 7919) % 613) as f32 / 8.0)
            .collect();
        sorted.sort_by(f32::total_cmp);
        for k in [1usize, 2, 350, 999, 1000] {
            let got = one(&ctx, &format!("SELECT kth_smallest(x, {k}) FROM t")).await;
            assert_eq!(got, ScalarValue::Float32(Some(sorted[k - 1])), "k = {k}");
        }
        for k in [0i64, 1001, -3] {
            let got = one(&ctx, &format!("SELECT kth_smallest(x, {k}) FROM t")).await;
            assert_eq!(got, ScalarValue::Float32(None), "k = {k}");
        }
        // k from a scalar subquery, as the retrieval SQL computes ceil(delta * N).
        let got = one(
            &ctx,
            "SELECT kth_smallest(x, (SELECT (count(*) * 35 + 99) / 100 FROM t)) FROM t",
        )
        .await;
        assert_eq!(got, ScalarValue::Float32(Some(sorted[349])));
    }

    #[tokio::test]
    async fn kth_smallest_skips_nulls_and_keeps_doubles_exact() {
        let ctx = context();
        let got = one(
            &ctx,
            "SELECT kth_smallest(x, 2) FROM (VALUES (CAST(NULL AS DOUBLE)), (0.1), (NULL), (0.3), (0.2)) v(x)",
        )
        .await;
        assert_eq!(got, ScalarValue::Float64(Some(0.2)));
        let got = one(
            &ctx,
            "SELECT kth_smallest(x, 1) FROM (VALUES (CAST(NULL AS DOUBLE))) v(x)",
        )
        .await;
        assert_eq!(got, ScalarValue::Float64(None));
        // Nulls among REAL values (the distances' type) are skipped too.
        let got = one(
            &ctx,
            "SELECT kth_smallest(x, 2) FROM (VALUES (CAST(NULL AS REAL)), (CAST(0.5 AS REAL)), \
             (NULL), (CAST(0.25 AS REAL)), (CAST(0.75 AS REAL))) v(x)",
        )
        .await;
        assert_eq!(got, ScalarValue::Float32(Some(0.5)));
    }

    #[tokio::test]
    async fn kth_smallest_rejects_a_varying_k_and_a_non_float() {
        let ctx = context();
        let err = ctx
            .sql("SELECT kth_smallest(x, k) FROM (VALUES (1.0, 1), (2.0, 2)) v(x, k)")
            .await
            .unwrap()
            .collect()
            .await
            .unwrap_err();
        assert!(err.to_string().contains("k must be the same"), "{err}");
        let err = ctx
            .sql("SELECT kth_smallest(x, 1) FROM (VALUES ('a')) v(x)")
            .await
            .unwrap_err();
        assert!(err.to_string().contains("REAL or DOUBLE"), "{err}");
    }
}
