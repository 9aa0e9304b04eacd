//! flowret's vector functions for DataFusion SQL, over the kernel of [`super::kernel`]:
//!
//! - `nearest_l2(z, targets)`: each row's Euclidean distance to its nearest vector of
//!   `targets`, a list of vectors, in practice an uncorrelated scalar subquery such as
//!   `(SELECT array_agg(z) FROM target_frames)`: DataFusion evaluates it once and passes it as
//!   one value, which is packed once and cached across batches. The FlowRetrieval score is the
//!   negative of this distance.
//! - `nearest_l2_index(z, targets)`: the 0-based position in `targets` of that nearest vector
//!   (aggregate with `array_agg(z ORDER BY ...)` to make positions meaningful).
//! - `nearest_l2_match(z, targets)`: both at once, as a struct `{distance, target}`, from one
//!   pass of the kernel (`m['distance']`, `m['target']`).
//! - `vector_sub(a, b)`, `vector_concat(a, b)`: element-wise difference and concatenation of
//!   vectors, as `FixedSizeList<Float32, D>` (for hand-built features such as
//!   ProprioRetrieval's `(state_t, ee_pos_{t+k} - ee_pos_t)`).
//! - `l2_distance(a, b)`: the plain distance of two vectors (either may be a constant).
//! - `knn(prior, target, k [, column])`: a table function, for each row of the `target` query
//!   its `k` nearest rows of the `prior` query by `column` (default `z`): the target's columns
//!   prefixed `target_`, the prior's prefixed `prior_` (vector columns left out), `rank`
//!   (1 = nearest) and `distance`. `prior` and `target` are SQL queries or table names. Among
//!   equally near prior rows the earlier row of the `prior` query wins: give it an `ORDER BY`
//!   for results that do not depend on scan order.
//!
//! - `kth_smallest(value, k)`: an aggregate, the exact k-th smallest value
//!   ([`super::order_stat`]), registered here with the rest.
//! - `log_kernel_density`, `scott_bandwidth` and `uniform_hash`: the density-ratio cut's
//!   functions ([`super::density_udf`]), registered here too.
//! - `manifest_order_key(role_order, distance, frame_ordinal)`: the manifest's ranking order as
//!   one integer ([`super::order_key`]).
//!
//! Vectors are `FixedSizeList<Float32, D>` read in place, or any list of floats (copied).
//! NULL vectors and mismatched dimensions are errors naming the function and row.

use std::hash::{Hash, Hasher};
use std::sync::Arc;

use arrow::array::{ArrayRef, Float32Array, RecordBatch, UInt32Array};
use arrow::compute::take;
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use datafusion::catalog::{Session, TableFunctionArgs, TableFunctionImpl};
use datafusion::common::{exec_err, plan_err, Result, ScalarValue};
use datafusion::datasource::{MemTable, TableProvider};
use datafusion::execution::SessionState;
use datafusion::logical_expr::{
    ColumnarValue, Expr, LogicalPlan, ScalarFunctionArgs, ScalarUDF, ScalarUDFImpl, Signature,
    TableType, Volatility,
};
use datafusion::prelude::SessionContext;

use super::kernel::{self, TargetSet};
use super::sets::{df_err, is_vector_set_type, is_vector_type, set_argument, SetCache};
use super::vectors;

/// Registers every function of this module in `ctx`.
pub fn register(ctx: &SessionContext) {
    register_with_pool(ctx, None);
}

/// Registers every function of this module in `ctx`, the kernel running on `pool` (`None`: the
/// caller's rayon pool, rayon's global one from DataFusion's threads). A job's `--threads`
/// bounds its retrieval through this.
pub fn register_with_pool(ctx: &SessionContext, pool: Option<Arc<rayon::ThreadPool>>) {
    for output in [
        NearestOutput::Distance,
        NearestOutput::Index,
        NearestOutput::Match,
    ] {
        ctx.register_udf(ScalarUDF::new_from_impl(NearestL2::new(
            output,
            pool.clone(),
        )));
    }
    for kind in [
        VectorOpKind::Sub,
        VectorOpKind::Concat,
        VectorOpKind::Distance,
    ] {
        ctx.register_udf(ScalarUDF::new_from_impl(VectorOp::new(kind)));
    }
    super::density_udf::register(ctx, pool.clone());
    super::dtw_udf::register(ctx, pool.clone());
    super::order_key::register(ctx);
    ctx.register_udtf("knn", Arc::new(KnnFunction { pool }));
    ctx.register_udaf(datafusion::logical_expr::AggregateUDF::new_from_impl(
        super::order_stat::KthSmallest::default(),
    ));
}

/// What `nearest_l2*` returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum NearestOutput {
    Distance,
    Index,
    Match,
}

fn match_fields() -> arrow::datatypes::Fields {
    vec![
        Field::new("distance", DataType::Float32, true),
        Field::new("target", DataType::UInt32, true),
    ]
    .into()
}

/// `nearest_l2(z, targets)` / `nearest_l2_index(z, targets)`.
#[derive(Debug)]
struct NearestL2 {
    output: NearestOutput,
    signature: Signature,
    cache: SetCache,
    pool: Option<Arc<rayon::ThreadPool>>,
}

/// Runs `f` on `pool`, or on the caller's rayon pool.
fn on_pool<T: Send>(pool: &Option<Arc<rayon::ThreadPool>>, f: impl FnOnce() -> T + Send) -> T {
    match pool {
        Some(p) => p.install(f),
        None => f(),
    }
}

impl NearestL2 {
    fn new(output: NearestOutput, pool: Option<Arc<rayon::ThreadPool>>) -> Self {
        NearestL2 {
            output,
            signature: Signature::any(2, Volatility::Immutable),
            cache: SetCache::default(),
            pool,
        }
    }
}

impl PartialEq for NearestL2 {
    fn eq(&self, other: &Self) -> bool {
        self.output == other.output
    }
}
impl Eq for NearestL2 {}
impl Hash for NearestL2 {
    fn hash<H: Hasher>(&self, state: &mut H) {
        self.output.hash(state)
    }
}

impl ScalarUDFImpl for NearestL2 {
    fn name(&self) -> &str {
        match self.output {
            NearestOutput::Distance => "nearest_l2",
            NearestOutput::Index => "nearest_l2_index",
            NearestOutput::Match => "nearest_l2_match",
        }
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, arg_types: &[DataType]) -> Result<DataType> {
        if !is_vector_type(&arg_types[0]) {
            return plan_err!(
                "{}: the first argument must be a vector column, got {}",
                self.name(),
                arg_types[0]
            );
        }
        if !is_vector_set_type(&arg_types[1]) {
            return plan_err!(
                "{}: the second argument must be a list of vectors such as (SELECT array_agg(z) FROM targets), got {}",
                self.name(),
                arg_types[1]
            );
        }
        Ok(match self.output {
            NearestOutput::Distance => DataType::Float32,
            NearestOutput::Index => DataType::UInt32,
            NearestOutput::Match => DataType::Struct(match_fields()),
        })
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> Result<ColumnarValue> {
        let name = self.name();
        let Some(set) = set_argument(name, &args.args[1])? else {
            return Ok(ColumnarValue::Array(arrow::array::new_empty_array(
                args.return_type(),
            )));
        };
        let targets = self.cache.packed(name, &set)?;
        let z = args.args[0].to_array(args.number_rows)?;
        let v = vectors::vectors("z", z.as_ref()).map_err(|e| df_err(name, e))?;
        if v.rows > 0 && v.dim != targets.dim() {
            return exec_err!(
                "{name}: vectors have {} elements but the targets have {}",
                v.dim,
                targets.dim()
            );
        }
        let nearest = if v.rows == 0 {
            vec![]
        } else {
            on_pool(&self.pool, || kernel::nearest(&v.values, &targets))
                .map_err(|e| df_err(name, e))?
        };
        let out: ArrayRef = match self.output {
            NearestOutput::Distance => Arc::new(Float32Array::from_iter_values(
                nearest.iter().map(|n| n.distance),
            )),
            NearestOutput::Index => Arc::new(UInt32Array::from_iter_values(
                nearest.iter().map(|n| n.target),
            )),
            NearestOutput::Match => Arc::new(arrow::array::StructArray::new(
                match_fields(),
                vec![
                    Arc::new(Float32Array::from_iter_values(
                        nearest.iter().map(|n| n.distance),
                    )),
                    Arc::new(UInt32Array::from_iter_values(
                        nearest.iter().map(|n| n.target),
                    )),
                ],
                None,
            )),
        };
        Ok(ColumnarValue::Array(out))
    }
}

/// Which two-vector function.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum VectorOpKind {
    Sub,
    Concat,
    Distance,
}

/// `vector_sub(a, b)`, `vector_concat(a, b)` and `l2_distance(a, b)`: row by row over two
/// vector arguments, either of which may be a constant.
#[derive(Debug, PartialEq, Eq, Hash)]
struct VectorOp {
    kind: VectorOpKind,
    signature: Signature,
}

impl VectorOp {
    fn new(kind: VectorOpKind) -> Self {
        VectorOp {
            kind,
            signature: Signature::any(2, Volatility::Immutable),
        }
    }
}

fn list_width(t: &DataType) -> Option<usize> {
    match t {
        DataType::FixedSizeList(_, d) => Some(*d as usize),
        _ => None,
    }
}

/// `FixedSizeList<Float32, width>`, what the vector functions return.
fn vector_of(width: usize) -> DataType {
    DataType::FixedSizeList(
        Arc::new(Field::new_list_field(DataType::Float32, true)),
        width as i32,
    )
}

impl ScalarUDFImpl for VectorOp {
    fn name(&self) -> &str {
        match self.kind {
            VectorOpKind::Sub => "vector_sub",
            VectorOpKind::Concat => "vector_concat",
            VectorOpKind::Distance => "l2_distance",
        }
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, arg_types: &[DataType]) -> Result<DataType> {
        let name = self.name();
        let mut widths = Vec::new();
        for t in arg_types {
            if !is_vector_type(t) {
                return plan_err!("{name}: arguments must be vectors, got {t}");
            }
            widths.push(list_width(t));
        }
        Ok(match (self.kind, widths[0], widths[1]) {
            (VectorOpKind::Distance, _, _) => DataType::Float32,
            (VectorOpKind::Sub, Some(a), Some(b)) if a != b => {
                return plan_err!("{name}: vectors of {a} and {b} elements")
            }
            (VectorOpKind::Sub, Some(a), _) | (VectorOpKind::Sub, _, Some(a)) => vector_of(a),
            (VectorOpKind::Concat, Some(a), Some(b)) => vector_of(a + b),
            _ => DataType::List(Arc::new(Field::new_list_field(DataType::Float32, true))),
        })
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> Result<ColumnarValue> {
        let name = self.name();
        let n = args.number_rows;
        // A constant argument stays one row, read for every output row.
        let operand = |c: &ColumnarValue| -> Result<(ArrayRef, bool)> {
            Ok(match c {
                ColumnarValue::Scalar(s) => (s.to_array()?, true),
                ColumnarValue::Array(a) => (a.clone(), false),
            })
        };
        let (a, a_const) = operand(&args.args[0])?;
        let (b, b_const) = operand(&args.args[1])?;
        let va = vectors::vectors("a", a.as_ref()).map_err(|e| df_err(name, e))?;
        let vb = vectors::vectors("b", b.as_ref()).map_err(|e| df_err(name, e))?;
        let (da, db) = (va.dim, vb.dim);
        if self.kind != VectorOpKind::Concat && da != db {
            return exec_err!("{name}: vectors of {da} and {db} elements");
        }
        fn row<'v>(v: &'v vectors::Vectors, constant: bool, i: usize) -> &'v [f32] {
            let i = if constant { 0 } else { i };
            &v.values[i * v.dim..(i + 1) * v.dim]
        }
        let rows = (0..n).map(|i| (row(&va, a_const, i), row(&vb, b_const, i)));
        let (values, width): (Vec<f32>, usize) = match self.kind {
            VectorOpKind::Distance => {
                let d = Float32Array::from_iter_values(rows.map(|(x, y)| kernel::l2(x, y)));
                return Ok(ColumnarValue::Array(Arc::new(d)));
            }
            VectorOpKind::Sub => (
                rows.flat_map(|(x, y)| x.iter().zip(y).map(|(p, q)| p - q))
                    .collect(),
                da,
            ),
            VectorOpKind::Concat => (
                rows.flat_map(|(x, y)| x.iter().chain(y).copied()).collect(),
                da + db,
            ),
        };
        let fsl = arrow::array::FixedSizeListArray::try_new(
            Arc::new(Field::new_list_field(DataType::Float32, true)),
            width as i32,
            Arc::new(Float32Array::from(values)),
            None,
        )?;
        let result: ArrayRef = match args.return_type() {
            DataType::FixedSizeList(..) => Arc::new(fsl),
            t => arrow::compute::cast(&fsl, t)?,
        };
        Ok(ColumnarValue::Array(result))
    }
}

/// The `knn(prior, target, k [, column])` table function.
#[derive(Debug)]
struct KnnFunction {
    pool: Option<Arc<rayon::ThreadPool>>,
}

/// Number of `knn` arguments without / with the optional column.
const KNN_ARGS: std::ops::RangeInclusive<usize> = 3..=4;

fn string_arg(e: &Expr, what: &str) -> Result<String> {
    match e {
        Expr::Literal(
            ScalarValue::Utf8(Some(s))
            | ScalarValue::LargeUtf8(Some(s))
            | ScalarValue::Utf8View(Some(s)),
            _,
        ) => Ok(s.clone()),
        other => plan_err!("knn: {what} must be a string (a query or a table name), got {other}"),
    }
}

/// A query string, or a bare table name read whole.
fn query_text(s: &str) -> String {
    let t = s.trim();
    if t.chars()
        .all(|c| c.is_alphanumeric() || c == '_' || c == '.')
    {
        format!("SELECT * FROM {t}")
    } else {
        t.to_string()
    }
}

impl TableFunctionImpl for KnnFunction {
    fn call_with_args(&self, args: TableFunctionArgs) -> Result<Arc<dyn TableProvider>> {
        let exprs = args.exprs();
        if !KNN_ARGS.contains(&exprs.len()) {
            return plan_err!(
                "knn(prior, target, k [, column]) takes 3 or 4 arguments, got {}",
                exprs.len()
            );
        }
        let prior_sql = query_text(&string_arg(&exprs[0], "prior")?);
        let target_sql = query_text(&string_arg(&exprs[1], "target")?);
        let k = match &exprs[2] {
            Expr::Literal(v, _) => match v.clone().cast_to(&DataType::UInt64) {
                Ok(ScalarValue::UInt64(Some(k))) if k > 0 => k as usize,
                _ => return plan_err!("knn: k must be a positive integer, got {v}"),
            },
            other => return plan_err!("knn: k must be a positive integer, got {other}"),
        };
        let column = match exprs.get(3) {
            Some(e) => string_arg(e, "column")?,
            None => "z".to_string(),
        };
        let Some(state) = args.session().as_any().downcast_ref::<SessionState>() else {
            return plan_err!("knn: needs a DataFusion SessionState");
        };
        // Planning resolves tables through the catalog, which for flowret's tables answers
        // without I/O; the future completes without a runtime of its own.
        let plan = |sql: &str| futures::executor::block_on(state.create_logical_plan(sql));
        let prior = plan(&prior_sql)?;
        let target = plan(&target_sql)?;
        let schema = knn_schema(&prior, &target, &column)?;
        Ok(Arc::new(KnnTable {
            prior,
            target,
            k,
            column,
            schema,
            pool: self.pool.clone(),
        }))
    }
}

fn side_fields(plan: &LogicalPlan, column: &str, prefix: &str) -> Result<Vec<Field>> {
    let s = plan.schema();
    let Some(f) = s.fields().iter().find(|f| f.name() == column) else {
        return plan_err!("knn: the {prefix} query has no column {column:?}");
    };
    if !is_vector_type(f.data_type()) {
        return plan_err!(
            "knn: {prefix} column {column:?} is {}, not a vector",
            f.data_type()
        );
    }
    Ok(s.fields()
        .iter()
        .filter(|f| f.name() != column)
        .map(|f| {
            Field::new(
                format!("{prefix}_{}", f.name()),
                f.data_type().clone(),
                f.is_nullable(),
            )
        })
        .collect())
}

fn knn_schema(prior: &LogicalPlan, target: &LogicalPlan, column: &str) -> Result<SchemaRef> {
    let mut fields = side_fields(target, column, "target")?;
    fields.extend(side_fields(prior, column, "prior")?);
    fields.push(Field::new("rank", DataType::UInt32, false));
    fields.push(Field::new("distance", DataType::Float32, false));
    Ok(Arc::new(Schema::new(fields)))
}

#[derive(Debug)]
struct KnnTable {
    prior: LogicalPlan,
    target: LogicalPlan,
    k: usize,
    column: String,
    schema: SchemaRef,
    pool: Option<Arc<rayon::ThreadPool>>,
}

/// A query's rows as one batch.
async fn collect_one(state: &dyn Session, plan: &LogicalPlan) -> Result<RecordBatch> {
    let physical = state.create_physical_plan(plan).await?;
    let schema = physical.schema();
    let batches = datafusion::physical_plan::collect(physical, state.task_ctx()).await?;
    Ok(arrow::compute::concat_batches(&schema, &batches)?)
}

impl KnnTable {
    fn compute(&self, prior: &RecordBatch, target: &RecordBatch) -> Result<RecordBatch> {
        let col = |b: &RecordBatch, side: &str| -> Result<ArrayRef> {
            b.column_by_name(&self.column)
                .cloned()
                .ok_or_else(|| df_err("knn", format!("{side} has no column {:?}", self.column)))
        };
        let (pz, tz) = (col(prior, "prior")?, col(target, "target")?);
        let pv = vectors::vectors("prior", pz.as_ref()).map_err(|e| df_err("knn", e))?;
        let tv = vectors::vectors("target", tz.as_ref()).map_err(|e| df_err("knn", e))?;
        let mut t_index = Vec::new();
        let mut p_index = Vec::new();
        let mut rank = Vec::new();
        let mut dist = Vec::new();
        if tv.rows > 0 && pv.rows > 0 {
            if pv.dim != tv.dim {
                return exec_err!(
                    "knn: prior vectors have {} elements, targets {}",
                    pv.dim,
                    tv.dim
                );
            }
            let set = TargetSet::new(&tv.values, tv.dim).map_err(|e| df_err("knn", e))?;
            let lists = on_pool(&self.pool, || kernel::knn(&pv.values, &set, self.k))
                .map_err(|e| df_err("knn", e))?;
            for (j, list) in lists.iter().enumerate() {
                for (r, n) in list.iter().enumerate() {
                    t_index.push(j as u32);
                    p_index.push(n.prior);
                    rank.push(r as u32 + 1);
                    dist.push(n.distance);
                }
            }
        }
        let (ti, pi) = (UInt32Array::from(t_index), UInt32Array::from(p_index));
        let mut columns: Vec<ArrayRef> = Vec::new();
        for (batch, idx) in [(target, &ti), (prior, &pi)] {
            for (f, c) in batch.schema().fields().iter().zip(batch.columns()) {
                if f.name() != &self.column {
                    columns.push(take(c.as_ref(), idx, None)?);
                }
            }
        }
        columns.push(Arc::new(UInt32Array::from(rank)));
        columns.push(Arc::new(Float32Array::from(dist)));
        Ok(RecordBatch::try_new(self.schema.clone(), columns)?)
    }
}

#[async_trait::async_trait]
impl TableProvider for KnnTable {
    fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }

    fn table_type(&self) -> TableType {
        TableType::Temporary
    }

    async fn scan(
        &self,
        state: &dyn Session,
        projection: Option<&Vec<usize>>,
        filters: &[Expr],
        limit: Option<usize>,
    ) -> Result<Arc<dyn datafusion::physical_plan::ExecutionPlan>> {
        let prior = collect_one(state, &self.prior).await?;
        let target = collect_one(state, &self.target).await?;
        let batch = self.compute(&prior, &target)?;
        MemTable::try_new(self.schema.clone(), vec![vec![batch]])?
            .scan(state, projection, filters, limit)
            .await
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::rng;
    use arrow::array::{Array, AsArray, FixedSizeListArray, Float32Array, UInt32Array};
    use arrow::datatypes::Float32Type;

    fn vectors_table(n: usize, d: usize, seed: u64) -> (RecordBatch, Vec<f32>) {
        let values: Vec<f32> = (0..n * d).map(|i| rng::normal(seed, 1, i as u64)).collect();
        let z = FixedSizeListArray::new(
            Arc::new(Field::new_list_field(DataType::Float32, true)),
            d as i32,
            Arc::new(Float32Array::from(values.clone())),
            None,
        );
        let id = UInt32Array::from_iter_values(0..n as u32);
        let schema = Arc::new(Schema::new(vec![
            Field::new("id", DataType::UInt32, false),
            Field::new("z", z.data_type().clone(), false),
        ]));
        (
            RecordBatch::try_new(schema, vec![Arc::new(id), Arc::new(z)]).unwrap(),
            values,
        )
    }

    async fn ctx_with(n: usize, m: usize, d: usize) -> (SessionContext, Vec<f32>, Vec<f32>) {
        let ctx = SessionContext::new();
        register(&ctx);
        let (p, pv) = vectors_table(n, d, 1);
        let (t, tv) = vectors_table(m, d, 2);
        // Several batches, so the UDF runs more than once with the cached target set.
        let parts: Vec<RecordBatch> = (0..n)
            .step_by(700)
            .map(|s| p.slice(s, 700.min(n - s)))
            .collect();
        ctx.register_table(
            "prior",
            Arc::new(MemTable::try_new(p.schema(), vec![parts]).unwrap()),
        )
        .unwrap();
        ctx.register_table(
            "target",
            Arc::new(MemTable::try_new(t.schema(), vec![vec![t]]).unwrap()),
        )
        .unwrap();
        (ctx, pv, tv)
    }

    #[tokio::test]
    async fn nearest_l2_matches_a_direct_computation() {
        let (n, m, d) = (3000, 150, 24);
        let (ctx, pv, tv) = ctx_with(n, m, d).await;
        let sql =
            "SELECT id, nearest_l2(z, (SELECT array_agg(z ORDER BY id) FROM target)) AS dist, \
                   nearest_l2_index(z, (SELECT array_agg(z ORDER BY id) FROM target)) AS j \
                   FROM prior ORDER BY id";
        let batches = ctx.sql(sql).await.unwrap().collect().await.unwrap();
        let b = arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap();
        assert_eq!(b.num_rows(), n);
        let dist = b.column(1).as_primitive::<Float32Type>();
        let idx = b.column(2).as_primitive::<arrow::datatypes::UInt32Type>();
        for i in 0..n {
            let x = &pv[i * d..(i + 1) * d];
            let (best, j) = tv
                .chunks_exact(d)
                .enumerate()
                .map(|(j, y)| (kernel::l2(x, y), j))
                .fold((f32::INFINITY, 0), |a, b| if b.0 < a.0 { b } else { a });
            assert!(
                (dist.value(i) - best).abs() <= 1e-5 * best.max(1.0),
                "row {i}"
            );
            assert_eq!(idx.value(i) as usize, j, "row {i}");
        }
        let plain = ctx
            .sql("SELECT l2_distance(p.z, t.z) FROM prior p JOIN target t ON p.id = t.id ORDER BY p.id LIMIT 1")
            .await
            .unwrap()
            .collect()
            .await
            .unwrap();
        let got = plain[0].column(0).as_primitive::<Float32Type>().value(0);
        assert!((got - kernel::l2(&pv[..d], &tv[..d])).abs() < 1e-5);
    }

    #[tokio::test]
    async fn knn_table_function_matches_brute_force() {
        let (n, m, d, k) = (900, 7, 8, 5);
        let (ctx, pv, tv) = ctx_with(n, m, d).await;
        let batches = ctx
            .sql("SELECT target_id, prior_id, rank, distance FROM knn('prior', 'SELECT id, z FROM target WHERE id < 5', 5) ORDER BY target_id, rank")
            .await
            .unwrap()
            .collect()
            .await
            .unwrap();
        let b = arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap();
        assert_eq!(b.num_rows(), 5 * k);
        let u = |c: usize| {
            b.column(c)
                .as_primitive::<arrow::datatypes::UInt32Type>()
                .clone()
        };
        let (tid, pid, rank) = (u(0), u(1), u(2));
        for row in 0..b.num_rows() {
            let j = tid.value(row) as usize;
            let y = &tv[j * d..(j + 1) * d];
            let mut all: Vec<(f32, usize)> = pv
                .chunks_exact(d)
                .enumerate()
                .map(|(i, x)| (kernel::l2(x, y), i))
                .collect();
            all.sort_by(|a, b| a.0.total_cmp(&b.0));
            assert_eq!(pid.value(row) as usize, all[rank.value(row) as usize - 1].1);
        }
        let _ = m;
    }

    #[tokio::test]
    async fn misuse_is_reported_by_name() {
        let (ctx, _, _) = ctx_with(10, 3, 4).await;
        let err = ctx
            .sql("SELECT nearest_l2(id, (SELECT array_agg(z) FROM target)) FROM prior")
            .await
            .unwrap_err();
        assert!(
            err.to_string()
                .contains("nearest_l2: the first argument must be a vector"),
            "{err}"
        );
        let err = ctx
            .sql("SELECT * FROM knn('prior', 'target', 0)")
            .await
            .unwrap_err();
        assert!(
            err.to_string().contains("k must be a positive integer"),
            "{err}"
        );
        let err = ctx
            .sql("SELECT * FROM knn('prior', 'target', 2, 'nope')")
            .await
            .unwrap_err();
        assert!(err.to_string().contains("no column \"nope\""), "{err}");
    }
}
