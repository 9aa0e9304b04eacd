//! List-valued scalar subqueries (target sets) shown in plans by their length, not their items.
//!
//! A target set reaches the kernel as an uncorrelated scalar subquery
//! (`nearest_l2_match(z, (SELECT array_agg(z ...) FROM target_frames))`), and DataFusion
//! displays a scalar subquery by its value: every float of every target vector. Its
//! projection does so as it starts each partition (the display names the projection's
//! per-expression metrics), so 2,000 targets of 64 floats were formatted four times before
//! the kernel could start, 50 ms of CPU on `flowret bench retrieve` (perf, `ryu::format32`
//! under `Projector::with_metrics`), and `EXPLAIN` printed pages of digits.
//! [`TerseListSubqueries`] wraps such subqueries, once planned, in [`ListSubquery`]: the same
//! value, read the same way, displayed as `scalar_subquery(<list of 2000>)`.

use std::fmt;
use std::sync::Arc;

use arrow::array::RecordBatch;
use arrow::datatypes::{DataType, FieldRef, Schema};
use datafusion::common::config::ConfigOptions;
use datafusion::common::tree_node::{Transformed, TreeNode};
use datafusion::common::{Result, ScalarValue};
use datafusion::logical_expr::sort_properties::ExprProperties;
use datafusion::logical_expr::ColumnarValue;
use datafusion::physical_expr::projection::ProjectionExpr;
use datafusion::physical_expr::scalar_subquery::ScalarSubqueryExpr;
use datafusion::physical_expr::PhysicalExpr;
use datafusion::physical_optimizer::PhysicalOptimizerRule;
use datafusion::physical_plan::projection::ProjectionExec;
use datafusion::physical_plan::ExecutionPlan;

/// A physical optimizer rule: in every projection, each scalar subquery whose value is a list
/// (a vector set, or any other list) becomes a [`ListSubquery`] over it. Nothing else changes:
/// the plan's schema, its partitioning and the values it computes are the same.
#[derive(Debug, Default)]
pub struct TerseListSubqueries;

impl PhysicalOptimizerRule for TerseListSubqueries {
    fn optimize(
        &self,
        plan: Arc<dyn ExecutionPlan>,
        _config: &ConfigOptions,
    ) -> Result<Arc<dyn ExecutionPlan>> {
        plan.transform_up(|node| {
            let Some(projection) = node.downcast_ref::<ProjectionExec>() else {
                return Ok(Transformed::no(node));
            };
            let input_schema = projection.input().schema();
            let mut changed = false;
            let mut exprs = Vec::with_capacity(projection.expr().len());
            for p in projection.expr() {
                let rewritten = p.expr.clone().transform_up(|e| wrap(e, &input_schema))?;
                changed |= rewritten.transformed;
                exprs.push(ProjectionExpr {
                    expr: rewritten.data,
                    alias: p.alias.clone(),
                });
            }
            if !changed {
                return Ok(Transformed::no(node));
            }
            let schema = projection.schema();
            let rebuilt = ProjectionExec::try_new_with_schema_metadata(
                exprs,
                projection.input().clone(),
                &schema,
            )?;
            Ok(Transformed::yes(Arc::new(rebuilt) as Arc<dyn ExecutionPlan>))
        })
        .map(|t| t.data)
    }

    fn name(&self) -> &str {
        "terse_list_subqueries"
    }

    fn schema_check(&self) -> bool {
        true
    }
}

/// `e` wrapped when it is a list-valued scalar subquery.
fn wrap(
    e: Arc<dyn PhysicalExpr>,
    input_schema: &Schema,
) -> Result<Transformed<Arc<dyn PhysicalExpr>>> {
    if e.downcast_ref::<ScalarSubqueryExpr>().is_none() {
        return Ok(Transformed::no(e));
    }
    match e.data_type(input_schema)? {
        DataType::List(_) | DataType::LargeList(_) | DataType::FixedSizeList(..) => Ok(
            Transformed::yes(Arc::new(ListSubquery { inner: e }) as Arc<dyn PhysicalExpr>),
        ),
        _ => Ok(Transformed::no(e)),
    }
}

/// A list-valued scalar subquery ([`ScalarSubqueryExpr`]) that displays its length instead of
/// its items; it evaluates to exactly the inner subquery's value.
#[derive(Debug, Eq, Hash)]
pub struct ListSubquery {
    inner: Arc<dyn PhysicalExpr>,
}

impl PartialEq for ListSubquery {
    fn eq(&self, other: &Self) -> bool {
        self.inner.as_ref() == other.inner.as_ref()
    }
}

impl fmt::Display for ListSubquery {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // A scalar subquery reads its value from the results its plan's ScalarSubqueryExec
        // filled in, whatever batch it is given; before that it is an error.
        let empty = RecordBatch::new_empty(Arc::new(Schema::empty()));
        match self.inner.evaluate(&empty) {
            Ok(ColumnarValue::Scalar(v)) => match list_len(&v) {
                Some(n) => write!(f, "scalar_subquery(<list of {n}>)"),
                None => write!(f, "scalar_subquery(NULL)"),
            },
            _ => write!(f, "scalar_subquery(<pending>)"),
        }
    }
}

/// Items in a list scalar (`None`: NULL or not a list).
fn list_len(v: &ScalarValue) -> Option<usize> {
    use arrow::array::Array;
    match v {
        ScalarValue::List(a) if a.is_valid(0) => Some(a.value_length(0) as usize),
        ScalarValue::LargeList(a) if a.is_valid(0) => Some(a.value_length(0) as usize),
        ScalarValue::FixedSizeList(a) if a.is_valid(0) => Some(a.value_length() as usize),
        _ => None,
    }
}

impl PhysicalExpr for ListSubquery {
    fn return_field(&self, input_schema: &Schema) -> Result<FieldRef> {
        self.inner.return_field(input_schema)
    }

    fn evaluate(&self, batch: &RecordBatch) -> Result<ColumnarValue> {
        self.inner.evaluate(batch)
    }

    // No children, like the subquery it wraps (whose value is not an input of the plan's):
    // a rewrite that walks expressions leaves both as they are.
    fn children(&self) -> Vec<&Arc<dyn PhysicalExpr>> {
        vec![]
    }

    fn with_new_children(
        self: Arc<Self>,
        _children: Vec<Arc<dyn PhysicalExpr>>,
    ) -> Result<Arc<dyn PhysicalExpr>> {
        Ok(self)
    }

    fn get_properties(&self, children: &[ExprProperties]) -> Result<ExprProperties> {
        self.inner.get_properties(children)
    }

    fn fmt_sql(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.inner.fmt_sql(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{AsArray, Int64Array};
    use arrow::datatypes::{Field, Int64Type};
    use datafusion::execution::SessionStateBuilder;
    use datafusion::physical_plan::{collect, displayable};
    use datafusion::prelude::SessionContext;

    fn session(with_rule: bool) -> SessionContext {
        let mut b = SessionStateBuilder::new().with_default_features();
        if with_rule {
            b = b.with_physical_optimizer_rule(Arc::new(TerseListSubqueries));
        }
        let ctx = SessionContext::new_with_state(b.build());
        let schema = Arc::new(Schema::new(vec![Field::new("x", DataType::Int64, false)]));
        let batch = RecordBatch::try_new(
            schema,
            vec![Arc::new(Int64Array::from(vec![123_456_789, 2, 3]))],
        )
        .expect("batch");
        ctx.register_batch("t", batch).expect("register");
        ctx
    }

    /// The plan after running `sql`, displayed, and its single Int64 column.
    async fn run(ctx: &SessionContext, sql: &str) -> (String, Vec<i64>) {
        let plan = ctx
            .sql(sql)
            .await
            .expect("plan")
            .create_physical_plan()
            .await
            .expect("physical plan");
        let batches = collect(plan.clone(), ctx.task_ctx()).await.expect("run");
        let values = batches
            .iter()
            .flat_map(|b| b.column(0).as_primitive::<Int64Type>().values().to_vec())
            .collect();
        let shown = displayable(plan.as_ref()).indent(true).to_string();
        (shown, values)
    }

    #[tokio::test]
    async fn a_list_subquery_is_shown_by_its_length_and_computes_the_same() {
        let sql = "SELECT x + CAST(cardinality((SELECT array_agg(x ORDER BY x) FROM t)) AS BIGINT) AS y, \
                   x + (SELECT max(x) FROM t) AS z FROM t ORDER BY y";
        let (plain_plan, plain) = run(&session(false), sql).await;
        let (terse_plan, terse) = run(&session(true), sql).await;
        assert_eq!(terse, plain);
        assert_eq!(terse, vec![5, 6, 123_456_792]);
        // Without the rule the list's items are in the plan; with it only their count, while
        // a number-valued subquery still shows its value.
        assert!(plain_plan.contains("2, 3, 123456789"), "{plain_plan}");
        assert!(
            terse_plan.contains("scalar_subquery(<list of 3>)"),
            "{terse_plan}"
        );
        assert!(!terse_plan.contains("2, 3, 123456789"), "{terse_plan}");
        assert!(
            terse_plan.contains("scalar_subquery(123456789)"),
            "{terse_plan}"
        );
    }

    #[test]
    fn list_lengths_of_list_scalars() {
        let list = |v: Option<Vec<Option<i64>>>| {
            ScalarValue::List(Arc::new(arrow::array::ListArray::from_iter_primitive::<
                Int64Type,
                _,
                _,
            >(vec![v])))
        };
        assert_eq!(list_len(&list(Some(vec![Some(1), Some(2)]))), Some(2));
        assert_eq!(list_len(&list(None)), None);
        assert_eq!(list_len(&ScalarValue::Int64(Some(1))), None);
    }
}
