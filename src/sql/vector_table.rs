//! A Hive-partitioned Parquet table that flowret scans itself, so that its vector columns
//! (`FixedSizeList<Float32, D>`, the embeddings' `z`) take the fast path of
//! [`crate::store::fixed_list`] instead of arrow-rs's generic list reader. Everything else
//! (the other columns, any chunk the fast path declines) is read by arrow-rs.
//!
//! The table behaves as a `ListingTable` over the same folder does: file columns in the
//! merged schema's order, then the partition columns (`Utf8`); a file lacking a column reads
//! NULL there; a column whose type differs between files is cast to the merged type. Filters
//! on partition columns prune whole files. Plain filters (no subquery, nothing volatile) are
//! exact: a partition-only one is decided by the pruning, any other is evaluated on each batch
//! as it is read, and a batch whose rows all pass goes on as read, not copied (DataFusion's own
//! filter re-assembles every batch it passes, vectors included). The rest are left to
//! DataFusion, which applies them above the scan.

use std::sync::Arc;

use arrow::array::{
    new_null_array, Array, ArrayRef, FixedSizeListArray, Float32Array, RecordBatch,
    RecordBatchOptions, StringArray,
};
use arrow::compute::{cast, concat_batches};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use datafusion::catalog::Session;
use datafusion::common::stats::{Precision, Statistics};
use datafusion::common::tree_node::{TreeNode, TreeNodeRecursion};
use datafusion::common::{DFSchema, Result as DfResult};
use datafusion::datasource::{TableProvider, TableType};
use datafusion::error::DataFusionError;
use datafusion::execution::TaskContext;
use datafusion::logical_expr::{Expr, TableProviderFilterPushDown};
use datafusion::physical_expr::LexOrdering;
use datafusion::physical_expr::PhysicalExpr;
use datafusion::physical_plan::empty::EmptyExec;
use datafusion::physical_plan::execution_plan::ReplaceChildrenOptions;
use datafusion::physical_plan::statistics::StatisticsArgs;
use datafusion::physical_plan::stream::RecordBatchStreamAdapter;
use datafusion::physical_plan::streaming::{PartitionStream, StreamingTableExec};
use datafusion::physical_plan::{
    DisplayAs, DisplayFormatType, ExecutionPlan, PlanProperties, SendableRecordBatchStream,
};
use futures::{StreamExt, TryStreamExt};
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;
use parquet::file::metadata::ParquetMetaData;

use crate::store::chunk_pool::ChunkPool;
use crate::store::fixed_list::{self, FetchedRanges};

/// One Parquet file of the table: what planning needs of its footer (row counts, column
/// sizes, the Arrow schema), kept; the footer itself is held only while a scan reads the file
/// and read again by the next one. A footer grows with the file's row groups, so a table of
/// many files would otherwise hold them all for the session's life (measured: 18.6 MB for the
/// 81 files of 10^6 embeddings, 1.9 MB for 9).
#[derive(Debug)]
pub struct TableFile {
    /// Location in the root's object store.
    pub path: ObjectPath,
    /// How errors name it.
    pub display: String,
    /// Its path on the local file system, when the root is local: vector chunks are then read
    /// into the scan's [`ChunkPool`] rather than fetched through the object store.
    pub local: Option<std::path::PathBuf>,
    pub size: u64,
    /// Values of the table's partition columns, outermost first.
    pub partition_values: Vec<String>,
    /// The file's Arrow schema.
    pub schema: SchemaRef,
    /// Rows in the file.
    pub num_rows: usize,
    /// Uncompressed bytes of each root column, by name.
    pub column_bytes: Vec<(String, usize)>,
    /// The footer while some scan holds it.
    footer: std::sync::Mutex<std::sync::Weak<ParquetMetaData>>,
}

impl TableFile {
    /// A file of the table from its footer (read when the session opens), which is summarised
    /// and let go.
    pub fn new(
        path: ObjectPath,
        display: String,
        local: Option<std::path::PathBuf>,
        size: u64,
        partition_values: Vec<String>,
        metadata: &ParquetMetaData,
        schema: SchemaRef,
    ) -> Self {
        let descr = metadata.file_metadata().schema_descr();
        let mut column_bytes: Vec<(String, usize)> = Vec::new();
        for rg in metadata.row_groups() {
            for (leaf, chunk) in rg.columns().iter().enumerate() {
                let name = descr.get_column_root(leaf).name();
                let bytes = chunk.uncompressed_size().max(0) as usize;
                match column_bytes.iter_mut().find(|(n, _)| n == name) {
                    Some((_, b)) => *b += bytes,
                    None => column_bytes.push((name.to_string(), bytes)),
                }
            }
        }
        TableFile {
            path,
            display,
            local,
            size,
            partition_values,
            schema,
            num_rows: metadata.file_metadata().num_rows().max(0) as usize,
            column_bytes,
            footer: std::sync::Mutex::new(std::sync::Weak::new()),
        }
    }

    /// Whether some scan holds the file's footer now.
    #[cfg(test)]
    pub fn holds_footer(&self) -> bool {
        self.footer
            .lock()
            .map(|w| w.strong_count() > 0)
            .unwrap_or(false)
    }

    /// The file's footer: the one a running scan holds, or read again.
    async fn footer(&self, store: &Arc<dyn ObjectStore>) -> DfResult<Arc<ParquetMetaData>> {
        if let Some(held) = self.footer.lock().ok().and_then(|w| w.upgrade()) {
            return Ok(held);
        }
        let read = Arc::new(
            read_footer(store.as_ref(), &self.path, self.size)
                .await
                .map_err(|e| failed(self, e))?,
        );
        if let Ok(mut w) = self.footer.lock() {
            *w = Arc::downgrade(&read);
        }
        Ok(read)
    }
}

/// Length of the Parquet tail: a 4-byte footer length and the `PAR1` magic.
const PARQUET_TAIL: u64 = 8;

/// Why a file's footer could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FooterError {
    /// Not Parquet, or cut short: the message says which.
    #[error("{0}")]
    NotParquet(String),
    #[error(transparent)]
    Object(#[from] object_store::Error),
    #[error(transparent)]
    Decode(#[from] parquet::errors::ParquetError),
}

/// Reads a Parquet file's footer from `store` in two ranged reads (the tail, then the footer).
pub async fn read_footer(
    store: &dyn ObjectStore,
    path: &ObjectPath,
    size: u64,
) -> Result<ParquetMetaData, FooterError> {
    if size < PARQUET_TAIL {
        return Err(FooterError::NotParquet(format!(
            "{size} bytes is too small for a Parquet file"
        )));
    }
    let tail = store.get_range(path, size - PARQUET_TAIL..size).await?;
    if &tail[4..] != b"PAR1" {
        return Err(FooterError::NotParquet(
            "no PAR1 magic at the end: not a Parquet file".into(),
        ));
    }
    let len = u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]) as u64;
    if len + PARQUET_TAIL > size {
        return Err(FooterError::NotParquet(format!(
            "footer length {len} exceeds the file"
        )));
    }
    let footer = store
        .get_range(path, size - PARQUET_TAIL - len..size - PARQUET_TAIL)
        .await?;
    Ok(parquet::file::metadata::ParquetMetaDataReader::decode_metadata(&footer)?)
}

/// The table: files, their merged schema and the partition columns after it.
#[derive(Debug)]
pub struct VectorTable {
    schema: SchemaRef,
    partitions: Vec<String>,
    files: Vec<Arc<TableFile>>,
    store: Arc<dyn ObjectStore>,
}

impl VectorTable {
    /// A table of `files` (in scan order) whose file columns merge to `file_schema`, with
    /// `partitions` (Utf8) appended.
    pub fn new(
        file_schema: &Schema,
        partitions: &[&str],
        files: Vec<TableFile>,
        store: Arc<dyn ObjectStore>,
    ) -> Self {
        let mut fields: Vec<Field> = file_schema
            .fields()
            .iter()
            .map(|f| f.as_ref().clone())
            .collect();
        fields.extend(
            partitions
                .iter()
                .map(|p| Field::new(*p, DataType::Utf8, false)),
        );
        VectorTable {
            schema: Arc::new(Schema::new(fields)),
            partitions: partitions.iter().map(|p| p.to_string()).collect(),
            files: files.into_iter().map(Arc::new).collect(),
            store,
        }
    }

    /// The table's files, in scan order.
    #[cfg(test)]
    pub fn files(&self) -> &[Arc<TableFile>] {
        &self.files
    }

    fn is_partition_filter(&self, e: &Expr) -> bool {
        let refs = e.column_refs();
        !refs.is_empty() && refs.iter().all(|c| self.partitions.contains(&c.name))
    }

    /// A partition filter that [`Self::prune`] decides exactly: one value per file, so the
    /// files it keeps hold only rows that pass.
    fn is_exact_partition_filter(&self, e: &Expr) -> bool {
        self.is_partition_filter(e) && Self::is_plain(e)
    }

    /// A filter the scan can evaluate itself, row by row: no subquery (planned elsewhere) and
    /// nothing volatile (a partition filter's one value per file would not do for it).
    fn is_plain(e: &Expr) -> bool {
        !e.is_volatile()
            && !e
                .exists(|x| {
                    Ok(matches!(
                        x,
                        Expr::ScalarSubquery(_)
                            | Expr::InSubquery(_)
                            | Expr::Exists(_)
                            | Expr::OuterReferenceColumn(..)
                    ))
                })
                .unwrap_or(true)
    }

    /// The files whose partition values pass every partition-only filter.
    fn prune(&self, state: &dyn Session, filters: &[Expr]) -> DfResult<Vec<Arc<TableFile>>> {
        let part_schema = Arc::new(Schema::new(
            self.partitions
                .iter()
                .map(|p| Field::new(p, DataType::Utf8, false))
                .collect::<Vec<_>>(),
        ));
        let df_schema = DFSchema::try_from(part_schema.as_ref().clone())?;
        // An inexact filter that cannot be planned over the partition values alone (one
        // holding a subquery, say) prunes nothing: DataFusion applies it above the scan too. An
        // exact one must be decided here, so its planning error is the query's.
        let mut exprs = Vec::new();
        for e in filters.iter().filter(|e| self.is_partition_filter(e)) {
            let exact = self.is_exact_partition_filter(e);
            match state.create_physical_expr(e.clone(), &df_schema) {
                Ok(p) => exprs.push((p, exact)),
                Err(err) if exact => return Err(err),
                Err(_) => {}
            }
        }
        let mut kept = Vec::new();
        for f in &self.files {
            let values: Vec<ArrayRef> = f
                .partition_values
                .iter()
                .map(|v| Arc::new(StringArray::from(vec![v.as_str()])) as ArrayRef)
                .collect();
            let row = RecordBatch::try_new(part_schema.clone(), values)?;
            let mut keep = true;
            for (e, exact) in &exprs {
                let v = match e.evaluate(&row).and_then(|v| v.into_array(1)) {
                    Ok(v) => v,
                    Err(err) if *exact => return Err(err),
                    Err(_) => continue,
                };
                let b = v.as_any().downcast_ref::<arrow::array::BooleanArray>();
                if b.is_none() && *exact {
                    return Err(DataFusionError::Plan(format!(
                        "filter {e} on the partition columns is not boolean"
                    )));
                }
                keep &= b.is_none_or(|b| b.is_valid(0) && b.value(0));
            }
            if keep {
                kept.push(f.clone());
            }
        }
        Ok(kept)
    }
}

#[async_trait::async_trait]
impl TableProvider for VectorTable {
    fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }

    fn table_type(&self) -> TableType {
        TableType::Base
    }

    fn supports_filters_pushdown(
        &self,
        filters: &[&Expr],
    ) -> DfResult<Vec<TableProviderFilterPushDown>> {
        Ok(filters
            .iter()
            .map(|e| {
                if Self::is_plain(e) {
                    TableProviderFilterPushDown::Exact
                } else if self.is_partition_filter(e) {
                    TableProviderFilterPushDown::Inexact
                } else {
                    TableProviderFilterPushDown::Unsupported
                }
            })
            .collect())
    }

    async fn scan(
        &self,
        state: &dyn Session,
        projection: Option<&Vec<usize>>,
        filters: &[Expr],
        limit: Option<usize>,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        let projected: Vec<usize> = match projection {
            Some(p) => p.clone(),
            None => (0..self.schema.fields().len()).collect(),
        };
        let out_schema = Arc::new(self.schema.project(&projected)?);
        let files = self.prune(state, filters)?;
        if files.is_empty() {
            return Ok(Arc::new(EmptyExec::new(out_schema)));
        }
        // The row filters (exact, so DataFusion does not apply them again) read their columns
        // after the projected ones; they are dropped once the filter has run.
        let row_filters: Vec<&Expr> = filters
            .iter()
            .filter(|e| Self::is_plain(e) && !self.is_partition_filter(e))
            .collect();
        let mut read = projected.clone();
        for e in &row_filters {
            for c in e.column_refs() {
                let i = self.schema.index_of(&c.name)?;
                if !read.contains(&i) {
                    read.push(i);
                }
            }
        }
        let read_schema = Arc::new(self.schema.project(&read)?);
        let predicate =
            match datafusion::logical_expr::utils::conjunction(row_filters.into_iter().cloned()) {
                Some(e) => {
                    Some(state.create_physical_expr(
                        e,
                        &DFSchema::try_from(read_schema.as_ref().clone())?,
                    )?)
                }
                None => None,
            };
        let groups = state.config().target_partitions().clamp(1, files.len());
        let mut grouped: Vec<Vec<Arc<TableFile>>> = vec![Vec::new(); groups];
        for (i, f) in files.into_iter().enumerate() {
            grouped[i % groups].push(f);
        }
        let scan = Arc::new(Scan {
            table: self.schema.clone(),
            partitions: self.partitions.clone(),
            projected: read,
            schema: read_schema,
            store: self.store.clone(),
            batch_size: state.config().batch_size(),
            predicate,
            output: out_schema.clone(),
            pool: ChunkPool::new(),
        });
        // What the optimizer needs to choose join sides: rows and the projected columns' bytes
        // per partition, from the footers.
        let names: Vec<&str> = scan
            .projected
            .iter()
            .map(|&i| self.schema.field(i).name().as_str())
            .collect();
        let sizes: Vec<(usize, usize)> = grouped
            .iter()
            .map(|files| {
                files.iter().fold((0, 0), |(rows, bytes), f| {
                    let column_bytes: usize = f
                        .column_bytes
                        .iter()
                        .filter(|(n, _)| names.contains(&n.as_str()))
                        .map(|(_, b)| b)
                        .sum();
                    (rows + f.num_rows, bytes + column_bytes)
                })
            })
            .collect();
        let streams: Vec<Arc<dyn PartitionStream>> = grouped
            .into_iter()
            .map(|files| {
                Arc::new(FileGroup {
                    scan: scan.clone(),
                    files,
                }) as Arc<dyn PartitionStream>
            })
            .collect();
        let inner: Arc<dyn ExecutionPlan> = Arc::new(StreamingTableExec::try_new(
            out_schema,
            streams,
            None,
            Vec::<LexOrdering>::new(),
            false,
            limit,
        )?);
        Ok(Arc::new(CountedScan { inner, sizes }))
    }
}

/// The scan's plan: DataFusion's streaming-table plan over the partition streams, with the
/// row counts and sizes the footers give (the streaming plan reports none, and without them
/// the optimizer hashes both sides of a join instead of collecting the small one).
#[derive(Debug)]
struct CountedScan {
    inner: Arc<dyn ExecutionPlan>,
    /// `(rows, bytes)` per partition.
    sizes: Vec<(usize, usize)>,
}

impl DisplayAs for CountedScan {
    fn fmt_as(&self, t: DisplayFormatType, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(
            f,
            "VectorScan: rows={}, ",
            self.sizes.iter().map(|s| s.0).sum::<usize>()
        )?;
        self.inner.fmt_as(t, f)
    }
}

impl ExecutionPlan for CountedScan {
    fn name(&self) -> &'static str {
        "VectorScan"
    }

    fn properties(&self) -> &Arc<PlanProperties> {
        self.inner.properties()
    }

    fn children(&self) -> Vec<&Arc<dyn ExecutionPlan>> {
        vec![]
    }

    fn apply_expressions(
        &self,
        _f: &mut dyn FnMut(&Arc<dyn PhysicalExpr>) -> DfResult<TreeNodeRecursion>,
    ) -> DfResult<TreeNodeRecursion> {
        Ok(TreeNodeRecursion::Continue)
    }

    fn replace_children(
        self: Arc<Self>,
        _: Vec<Arc<dyn ExecutionPlan>>,
        _: ReplaceChildrenOptions,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        Ok(self)
    }

    fn with_new_children(
        self: Arc<Self>,
        _: Vec<Arc<dyn ExecutionPlan>>,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        Ok(self)
    }

    fn execute(
        &self,
        partition: usize,
        context: Arc<TaskContext>,
    ) -> DfResult<SendableRecordBatchStream> {
        self.inner.execute(partition, context)
    }

    fn statistics_from_inputs(
        &self,
        _input_stats: &[Arc<Statistics>],
        args: &StatisticsArgs,
    ) -> DfResult<Arc<Statistics>> {
        let (rows, bytes) = match args.partition() {
            Some(p) => self.sizes.get(p).copied().unwrap_or_default(),
            None => self
                .sizes
                .iter()
                .fold((0, 0), |a, s| (a.0 + s.0, a.1 + s.1)),
        };
        Ok(Arc::new(
            Statistics::new_unknown(&self.schema())
                .with_num_rows(Precision::Inexact(rows))
                .with_total_byte_size(Precision::Inexact(bytes)),
        ))
    }
}

/// What every partition of one scan shares.
#[derive(Debug)]
struct Scan {
    table: SchemaRef,
    partitions: Vec<String>,
    /// Table column indices read, in order: the projection's, then the row filter's.
    projected: Vec<usize>,
    /// The schema of what is read (`projected`).
    schema: SchemaRef,
    store: Arc<dyn ObjectStore>,
    batch_size: usize,
    /// The exact row filters, over `schema`.
    predicate: Option<Arc<dyn PhysicalExpr>>,
    /// The scan's output: `schema`'s first columns, the projection's.
    output: SchemaRef,
    /// Buffers for the vector chunks of local files, used again once their arrays are dropped.
    pool: Arc<ChunkPool>,
}

impl Scan {
    /// `batch` (read, of `schema`) as the scan's output: the rows that pass the predicate, the
    /// projection's columns.
    fn finish(&self, batch: RecordBatch) -> DfResult<RecordBatch> {
        let batch = match &self.predicate {
            None => batch,
            Some(p) => {
                let v = p.evaluate(&batch)?.into_array(batch.num_rows())?;
                let keep = v
                    .as_any()
                    .downcast_ref::<arrow::array::BooleanArray>()
                    .ok_or_else(|| DataFusionError::Plan(format!("filter {p} is not boolean")))?;
                // All pass: the batch as read (its vectors not copied).
                if keep.null_count() == 0 && keep.true_count() == batch.num_rows() {
                    batch
                } else {
                    arrow::compute::filter_record_batch(&batch, keep)?
                }
            }
        };
        let columns = batch.columns()[..self.output.fields().len()].to_vec();
        Ok(RecordBatch::try_new_with_options(
            self.output.clone(),
            columns,
            &RecordBatchOptions::new().with_row_count(Some(batch.num_rows())),
        )?)
    }
}

/// One partition of a scan: its files, read row group by row group.
#[derive(Debug)]
struct FileGroup {
    scan: Arc<Scan>,
    files: Vec<Arc<TableFile>>,
}

impl PartitionStream for FileGroup {
    fn schema(&self) -> &SchemaRef {
        &self.scan.output
    }

    fn execute(&self, _ctx: Arc<TaskContext>) -> SendableRecordBatchStream {
        // File by file: a file's footer is read when the stream reaches it and let go when
        // the stream moves on, so a scan holds one footer per partition at a time.
        let scan = self.scan.clone();
        let finish = self.scan.clone();
        let stream = futures::stream::iter(self.files.clone())
            .then(move |file| {
                let scan = scan.clone();
                async move {
                    let footer = file.footer(&scan.store).await?;
                    let groups = 0..footer.num_row_groups();
                    let scan = scan.clone();
                    Ok::<_, DataFusionError>(futures::stream::iter(groups).then(move |rg| {
                        let (scan, file, footer) = (scan.clone(), file.clone(), footer.clone());
                        async move { scan.row_group(&file, &footer, rg).await }
                    }))
                }
            })
            .try_flatten()
            .map_ok(|batches| futures::stream::iter(batches.into_iter().map(Ok)))
            .try_flatten()
            .and_then(move |batch| std::future::ready(finish.finish(batch)));
        Box::pin(RecordBatchStreamAdapter::new(
            self.scan.output.clone(),
            stream,
        ))
    }
}

/// `array` as the table's type `want` (a file's type may be narrower: see `merge_schemas`).
fn conform(array: ArrayRef, want: &DataType) -> DfResult<ArrayRef> {
    if array.data_type() == want {
        Ok(array)
    } else {
        Ok(cast(&array, want)?)
    }
}

fn failed(file: &TableFile, what: impl std::fmt::Display) -> DataFusionError {
    DataFusionError::Execution(format!("{}: {what}", file.display))
}

impl Scan {
    /// Row group `rg` of `file` in the scan's columns, as batches of at most `batch_size` rows.
    async fn row_group(
        &self,
        file: &TableFile,
        footer: &Arc<ParquetMetaData>,
        rg: usize,
    ) -> DfResult<Vec<RecordBatch>> {
        let meta = footer.row_group(rg);
        let rows = meta.num_rows() as usize;
        let descr = footer.file_metadata().schema_descr();
        let mut columns: Vec<Option<ArrayRef>> = vec![None; self.projected.len()];
        // File columns left to arrow-rs: (output index, file root index).
        let mut via_arrow: Vec<(usize, usize)> = Vec::new();
        for (out, &ti) in self.projected.iter().enumerate() {
            let field = self.table.field(ti);
            if let Some(p) = self.partitions.iter().position(|p| p == field.name()) {
                let value = file
                    .partition_values
                    .get(p)
                    .map(String::as_str)
                    .unwrap_or("");
                columns[out] = Some(Arc::new(StringArray::from(vec![value; rows])) as ArrayRef);
                continue;
            }
            let Ok(fi) = file.schema.index_of(field.name()) else {
                columns[out] = Some(new_null_array(field.data_type(), rows));
                continue;
            };
            if let Some(array) = self.fast_vectors(file, footer, rg, fi).await? {
                columns[out] = Some(conform(array, field.data_type())?);
            } else {
                via_arrow.push((out, fi));
            }
        }
        if !via_arrow.is_empty() {
            let roots: Vec<usize> = via_arrow.iter().map(|&(_, fi)| fi).collect();
            // Only the chunks of these columns, fetched in one request, decoded by arrow-rs.
            let leaves: Vec<usize> = (0..descr.num_columns())
                .filter(|&l| roots.contains(&descr.get_column_root_idx(l)))
                .collect();
            let ranges: Vec<std::ops::Range<u64>> = leaves
                .iter()
                .map(|&l| {
                    // Not negative: the footer passed `store::parquet::check_footer`.
                    let (start, len) =
                        crate::store::parquet::byte_range(meta.column(l)).unwrap_or_default();
                    start..start + len
                })
                .collect();
            let fetched = self
                .store
                .get_ranges(&file.path, &ranges)
                .await
                .map_err(|e| failed(file, e))?;
            let bytes = FetchedRanges::new(
                ranges.iter().map(|r| r.start).zip(fetched).collect(),
                file.size,
            );
            let arrow_meta = crate::store::parquet::reader_metadata(footer.clone())
                .map_err(|e| failed(file, e))?;
            let reader = ParquetRecordBatchReaderBuilder::new_with_metadata(bytes, arrow_meta)
                .with_projection(ProjectionMask::roots(descr, roots))
                .with_row_groups(vec![rg])
                .with_batch_size(rows.max(1))
                .build()
                .map_err(|e| failed(file, e))?;
            let batches: Vec<RecordBatch> = reader
                .collect::<Result<_, _>>()
                .map_err(|e| failed(file, e))?;
            let batch = match batches.first() {
                Some(b) => concat_batches(&b.schema(), &batches)?,
                None => return Err(failed(file, format!("row group {rg} read no rows"))),
            };
            for (out, fi) in via_arrow {
                let name = file.schema.field(fi).name();
                let array = batch.column_by_name(name).cloned().ok_or_else(|| {
                    failed(file, format!("column {name:?} missing after reading"))
                })?;
                let want = self.schema.field(out).data_type();
                columns[out] = Some(conform(array, want)?);
            }
        }
        let columns: Vec<ArrayRef> = columns
            .into_iter()
            .map(|c| c.ok_or_else(|| failed(file, "a column was not read")))
            .collect::<DfResult<_>>()?;
        // With the row count given, so that a scan of no columns (`count(*)`) still counts.
        let batch = RecordBatch::try_new_with_options(
            self.schema.clone(),
            columns,
            &RecordBatchOptions::new().with_row_count(Some(rows)),
        )?;
        let step = self.batch_size.max(1);
        Ok((0..rows)
            .step_by(step)
            .map(|start| batch.slice(start, step.min(rows - start)))
            .collect())
    }

    /// File column `fi` of row group `rg` through the fast path, when it is a vector column
    /// the fast path takes; `None` leaves it to arrow-rs.
    async fn fast_vectors(
        &self,
        file: &TableFile,
        footer: &ParquetMetaData,
        rg: usize,
        fi: usize,
    ) -> DfResult<Option<ArrayRef>> {
        let field = file.schema.field(fi);
        let descr = footer.file_metadata().schema_descr();
        let Some((leaf, width)) = fixed_list::vector_leaf(field, descr, fi) else {
            return Ok(None);
        };
        let meta = footer.row_group(rg);
        let chunk = meta.column(leaf);
        let column = descr.column(leaf);
        if !fixed_list::may_decode(&column, chunk) {
            return Ok(None);
        }
        // The footer's claim, checked before a buffer is sized by it.
        let Some(range) = fixed_list::chunk_range(chunk, file.size) else {
            let (start, len) = crate::store::parquet::byte_range(chunk).unwrap_or_default();
            return Err(failed(
                file,
                format!(
                    "row group {rg}, column {:?}: its chunk (bytes {start}..+{len}) ends past the file's {} bytes",
                    field.name(),
                    file.size
                ),
            ));
        };
        let (start, len) = (range.start, range.end - range.start);
        let bytes = match &file.local {
            Some(path) => {
                let (pool, path) = (Arc::clone(&self.pool), path.clone());
                let len = usize::try_from(len).map_err(|e| failed(file, e))?;
                tokio::task::spawn_blocking(move || pool.read(&path, start, len))
                    .await
                    .map_err(|e| failed(file, e))?
                    .map_err(|e| failed(file, format!("row group {rg}: {e}")))?
            }
            None => self
                .store
                .get_range(&file.path, start..start + len)
                .await
                .map_err(|e| failed(file, e))?,
        };
        let rows = meta.num_rows() as usize;
        let Some(values) = fixed_list::decode(&column, chunk, bytes, rows, width, Some(&self.pool))
            .map_err(|e| {
                failed(
                    file,
                    format!("column {:?}, row group {rg}: {e}", field.name()),
                )
            })?
        else {
            return Ok(None);
        };
        // The list type the leaf was found in (its item field's name and nullability kept).
        let DataType::FixedSizeList(item, list_width) = field.data_type() else {
            return Ok(None);
        };
        let array = FixedSizeListArray::try_new(
            item.clone(),
            *list_width,
            Arc::new(Float32Array::new(values, None)),
            None,
        )?;
        Ok(Some(Arc::new(array)))
    }
}
