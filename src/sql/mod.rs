//! `flowret sql`: DataFusion over a dataset root, with every table of the root registered.
//!
//! Tables: `frames`, `episodes` and `flows` (Hive-partitioned by `dataset`), `embeddings`
//! (by `model` and `dataset`), `vae_loss` (every model's loss log), `manifest` (every retrieval
//! run's manifest, with its `run` column), `retrievals` (one row per run's summary), `jobs` (one
//! row per unit ledger record) and `job_errors` (every quarantined record). flowret's vector
//! functions (`nearest_l2`, `knn`, ...) are registered ([`crate::retrieval::udf`]). Datasets may differ in their
//! source columns and vector widths; the table schema is the union of the datasets' columns, a
//! column missing from a dataset reads as NULL, and vector columns whose width differs between
//! datasets are widened to `List<Float32>`. `embeddings` is scanned by flowret itself
//! ([`vector_table`]), so its vectors skip arrow-rs's list reader; the others are DataFusion
//! `ListingTable`s.

use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use datafusion::datasource::file_format::parquet::ParquetFormat;
use datafusion::datasource::listing::{
    ListingOptions, ListingTable, ListingTableConfig, ListingTableUrl,
};
use datafusion::datasource::MemTable;
use datafusion::prelude::{SessionConfig, SessionContext};
use futures::{StreamExt, TryStreamExt};
use object_store::local::LocalFileSystem;
use object_store::path::Path as ObjectPath;
use object_store::ObjectStore;
use parquet::file::metadata::ParquetMetaData;

use crate::job::ledger;
use crate::schema::{self, SchemaError};
use crate::store::{layout, Root, StoreError};

pub mod compose;
pub mod spill_budget;
mod vector_table;

/// Footers read at once when building table schemas.
const FOOTER_READ_CONCURRENCY: usize = 16;

/// Errors of the SQL layer.
#[derive(Debug, thiserror::Error)]
pub enum SqlError {
    #[error(transparent)]
    DataFusion(#[from] datafusion::error::DataFusionError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Schema(#[from] SchemaError),
    #[error(transparent)]
    Ledger(#[from] ledger::LedgerError),
    #[error("{path}: cannot read Parquet footer: {source}")]
    Footer {
        path: String,
        source: parquet::errors::ParquetError,
    },
    #[error("{path}: {source}")]
    Object {
        path: String,
        source: object_store::Error,
    },
    #[error("output format {format}: {problem}")]
    Format { format: String, problem: String },
}

crate::choice_enum! {
    /// Output formats of `flowret sql`.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum OutputFormat {
        /// Aligned text table.
        Table = "table",
        /// CSV with a header row.
        Csv = "csv",
        /// A JSON array of row objects.
        Json = "json",
        /// Newline-delimited JSON, one object per row.
        Ndjson = "ndjson",
        /// Parquet (with `--out FILE`).
        Parquet = "parquet",
    }
}

/// Merges two datasets' versions of a column; `None` when they cannot share one column.
/// Integers widen to Int64, mixed numbers to Float64, lists of different widths or element
/// types to `List` of the merged element.
fn merge_type(a: &DataType, b: &DataType) -> Option<DataType> {
    if a == b {
        return Some(a.clone());
    }
    if a.is_numeric() && b.is_numeric() {
        return Some(if a.is_integer() && b.is_integer() {
            DataType::Int64
        } else {
            DataType::Float64
        });
    }
    let item = |t: &DataType| match t {
        DataType::FixedSizeList(f, _) | DataType::List(f) => Some(f.data_type().clone()),
        _ => None,
    };
    let (x, y) = (item(a)?, item(b)?);
    let merged = merge_type(&x, &y)?;
    Some(DataType::List(Arc::new(Field::new_list_field(
        merged, true,
    ))))
}

/// The union of per-dataset schemas, in first-seen column order. Columns a dataset lacks
/// become nullable; columns whose types cannot be reconciled are left out with a warning.
pub fn merge_schemas(parts: &[(String, SchemaRef)]) -> (SchemaRef, Vec<String>) {
    let mut fields: Vec<Field> = Vec::new();
    let mut dropped: Vec<String> = Vec::new();
    let mut warnings = Vec::new();
    for (dataset, s) in parts {
        for f in s.fields() {
            if dropped.contains(f.name()) {
                continue;
            }
            match fields.iter_mut().position(|x| x.name() == f.name()) {
                None => fields.push(f.as_ref().clone().with_metadata(Default::default())),
                Some(i) => match merge_type(fields[i].data_type(), f.data_type()) {
                    Some(t) => {
                        let nullable = fields[i].is_nullable() || f.is_nullable();
                        fields[i] = Field::new(f.name(), t, nullable);
                    }
                    None => {
                        warnings.push(format!(
                            "column {:?} has type {} in dataset {dataset} but {} elsewhere; left out of the table",
                            f.name(),
                            f.data_type(),
                            fields[i].data_type()
                        ));
                        dropped.push(f.name().clone());
                        fields.remove(i);
                    }
                },
            }
        }
    }
    // A column absent from some dataset reads as NULL there.
    for f in fields.iter_mut() {
        if parts
            .iter()
            .any(|(_, s)| s.field_with_name(f.name()).is_err())
        {
            *f = f.clone().with_nullable(true);
        }
    }
    (Arc::new(Schema::new(fields)), warnings)
}

/// Reads a Parquet file's footer (two ranged reads) and returns it with its Arrow schema, after
/// checking its flowret schema version.
async fn footer_schema(
    store: Arc<dyn ObjectStore>,
    path: ObjectPath,
    size: u64,
    display: String,
) -> Result<(ParquetMetaData, SchemaRef), SqlError> {
    let meta = vector_table::read_footer(store.as_ref(), &path, size)
        .await
        .map_err(|e| match e {
            vector_table::FooterError::Object(source) => SqlError::Object {
                path: display.clone(),
                source,
            },
            vector_table::FooterError::Decode(source) => SqlError::Footer {
                path: display.clone(),
                source,
            },
            vector_table::FooterError::NotParquet(what) => SqlError::Footer {
                path: display.clone(),
                source: parquet::errors::ParquetError::General(what),
            },
        })?;
    let schema = crate::store::parquet::arrow_schema(&meta).map_err(|source| SqlError::Footer {
        path: display.clone(),
        source,
    })?;
    schema::check_version(&display, schema.metadata())?;
    Ok((meta, Arc::new(schema)))
}

/// A table folder's files and schemas, as [`table_schemas`] reads them.
struct TableFolder {
    /// One schema per value of the partition columns (e.g. per dataset), merged over its files.
    parts: Vec<(String, SchemaRef)>,
    /// Every file with its footer, in path order.
    files: Vec<vector_table::TableFile>,
    warnings: Vec<String>,
}

/// Per-partition file schemas of a Hive-partitioned table folder, and its files.
async fn table_schemas(
    root: &Root,
    table: &str,
    partitions: &[&str],
) -> Result<TableFolder, SqlError> {
    let store = root.object_store();
    let base = ObjectPath::from_url_path(root.url().path()).map_err(|e| SqlError::Object {
        path: root.display().to_string(),
        source: object_store::Error::InvalidPath { source: e },
    })?;
    let prefix = base.clone().join(table);
    if let Some(local) = root.local_path() {
        if !local.join(table).exists() {
            return Ok(TableFolder {
                parts: vec![],
                files: vec![],
                warnings: vec![],
            });
        }
    }
    let metas: Vec<_> = store
        .list(Some(&prefix))
        .try_collect()
        .await
        .map_err(|source| SqlError::Object {
            path: format!("{}/{table}", root.display()),
            source,
        })?;
    let mut files: Vec<(Vec<String>, ObjectPath, u64)> = metas
        .into_iter()
        .filter(|m| layout::is_table_file(m.location.filename().unwrap_or("")))
        .filter_map(|m| {
            let rel: Vec<String> = m
                .location
                .prefix_match(&prefix)?
                .map(|p| p.as_ref().to_string())
                .collect();
            let mut group = Vec::new();
            for (i, p) in partitions.iter().enumerate() {
                group.push(rel.get(i)?.strip_prefix(&format!("{p}="))?.to_string());
            }
            Some((group, m.location, m.size))
        })
        .collect();
    // In the order of the partition key as one string ("model/dataset"), as the schemas
    // below group by it.
    files.sort_by_cached_key(|f| (f.0.join("/"), f.1.as_ref().to_string()));
    let footers: Vec<vector_table::TableFile> =
        futures::stream::iter(files.into_iter().map(|(partition_values, path, size)| {
            let display = format!(
                "{}/{}",
                root.display().trim_end_matches('/'),
                path.as_ref()
                    .trim_start_matches(base.as_ref())
                    .trim_start_matches('/')
            );
            let store = Arc::clone(&store);
            // A local root's object paths are file-system paths under its store's root.
            let local = root
                .local_path()
                .and_then(|_| LocalFileSystem::new().path_to_filesystem(&path).ok());
            async move {
                let (metadata, schema) =
                    footer_schema(store, path.clone(), size, display.clone()).await?;
                Ok::<_, SqlError>(vector_table::TableFile::new(
                    path,
                    display,
                    local,
                    size,
                    partition_values,
                    &metadata,
                    schema,
                ))
            }
        }))
        .buffered(FOOTER_READ_CONCURRENCY)
        .try_collect()
        .await?;
    let schemas: Vec<(String, SchemaRef)> = footers
        .iter()
        .map(|f| (f.partition_values.join("/"), f.schema.clone()))
        .collect();
    // One schema per dataset: files of a dataset share a layout; if they do not (a source
    // re-ingested with another features.json), merge them like datasets.
    let mut per_dataset: Vec<(String, Vec<(String, SchemaRef)>)> = Vec::new();
    for (d, s) in schemas {
        match per_dataset.last_mut() {
            Some((last, v)) if *last == d => v.push((d.clone(), s)),
            _ => per_dataset.push((d.clone(), vec![(d, s)])),
        }
    }
    let mut warnings = Vec::new();
    let parts = per_dataset
        .into_iter()
        .map(|(d, v)| {
            let (s, w) = merge_schemas(&v);
            warnings.extend(w);
            (d, s)
        })
        .collect();
    Ok(TableFolder {
        parts,
        files: footers,
        warnings,
    })
}

async fn register_table(
    ctx: &SessionContext,
    root: &Root,
    table: &str,
    empty: Vec<Field>,
) -> Result<Vec<String>, SqlError> {
    register_partitioned(
        ctx,
        root,
        table,
        table,
        &["dataset"],
        empty,
        Scanner::Listing,
    )
    .await
}

/// Who scans a registered table's files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scanner {
    /// DataFusion's `ListingTable` (arrow-rs's Parquet reader, statistics pruning).
    Listing,
    /// flowret's [`vector_table::VectorTable`], whose vector columns skip arrow-rs's list
    /// reader: for tables of many fixed-size vectors.
    Vectors,
}

/// Registers the Parquet files under `folder` as `table`, with Hive partition columns
/// `partitions` (outermost first), scanned by `scanner`; an empty folder gives an empty table
/// of `empty` columns.
async fn register_partitioned(
    ctx: &SessionContext,
    root: &Root,
    table: &str,
    folder: &str,
    partitions: &[&str],
    empty: Vec<Field>,
    scanner: Scanner,
) -> Result<Vec<String>, SqlError> {
    let TableFolder {
        parts,
        files,
        mut warnings,
    } = table_schemas(root, folder, partitions).await?;
    if parts.is_empty() {
        let mut fields: Vec<Field> = partitions
            .iter()
            .map(|p| Field::new(*p, DataType::Utf8, false))
            .collect();
        fields.extend(empty);
        let schema = Arc::new(Schema::new(fields));
        ctx.register_table(table, Arc::new(MemTable::try_new(schema, vec![vec![]])?))?;
        return Ok(warnings);
    }
    let (schema, w) = merge_schemas(&parts);
    warnings.extend(w);
    if scanner == Scanner::Vectors {
        let t = vector_table::VectorTable::new(&schema, partitions, files, root.object_store());
        ctx.register_table(table, Arc::new(t))?;
        return Ok(warnings);
    }
    let url = ListingTableUrl::parse(format!("{}{folder}/", root.url()))?;
    let options = ListingOptions::new(Arc::new(ParquetFormat::default()))
        .with_file_extension(".parquet")
        .with_table_partition_cols(
            partitions
                .iter()
                .map(|p| (p.to_string(), DataType::Utf8))
                .collect(),
        );
    let config = ListingTableConfig::new(url)
        .with_listing_options(options)
        .with_schema(schema);
    ctx.register_table(table, Arc::new(ListingTable::try_new(config)?))?;
    Ok(warnings)
}

/// The ledger as two tables, `jobs` (one row per unit record) and `job_errors` (one row per
/// quarantined record), and the retrieval summaries. Synchronous: read before a [`session`] is
/// built.
fn ledger_tables(root: &Root) -> Result<LedgerTables, SqlError> {
    let mut stage = vec![];
    let mut unit = vec![];
    let mut status = vec![];
    let mut rows = vec![];
    let mut quarantined = vec![];
    let mut error: Vec<Option<String>> = vec![];
    let mut finished = vec![];
    let mut config = vec![];
    let mut e_cols: [Vec<Option<String>>; 5] = Default::default();
    let mut e_nums: [Vec<Option<u64>>; 2] = Default::default();
    for st in ledger::stages(root)? {
        for r in ledger::read_records(root, &st)? {
            for q in &r.quarantined {
                e_cols[0].push(Some(st.clone()));
                e_cols[1].push(Some(r.unit.clone()));
                e_cols[2].push(Some(q.file.clone()));
                e_cols[3].push(q.key.clone());
                e_cols[4].push(Some(q.reason.clone()));
                e_nums[0].push(q.record);
                e_nums[1].push(q.offset);
            }
            stage.push(st.clone());
            unit.push(r.unit.clone());
            status.push(match r.status {
                ledger::UnitStatus::Done => "done",
                ledger::UnitStatus::Failed => "failed",
            });
            rows.push(r.rows);
            quarantined.push(r.quarantined.len() as u64);
            error.push(r.error.clone());
            finished.push(r.finished_unix_ms);
            config.push(r.config_hash.clone());
        }
    }
    let s = |v: Vec<String>| -> ArrayRef { Arc::new(StringArray::from(v)) };
    let jobs_schema = Arc::new(Schema::new(vec![
        Field::new("stage", DataType::Utf8, false),
        Field::new("unit", DataType::Utf8, false),
        Field::new("status", DataType::Utf8, false),
        Field::new("rows", DataType::UInt64, false),
        Field::new("quarantined", DataType::UInt64, false),
        Field::new("error", DataType::Utf8, true),
        Field::new("finished_unix_ms", DataType::UInt64, false),
        Field::new("config_hash", DataType::Utf8, false),
    ]));
    let jobs = RecordBatch::try_new(
        jobs_schema,
        vec![
            s(stage),
            s(unit),
            Arc::new(StringArray::from(status)),
            Arc::new(UInt64Array::from(rows)),
            Arc::new(UInt64Array::from(quarantined)),
            Arc::new(StringArray::from(error)),
            Arc::new(UInt64Array::from(finished)),
            s(config),
        ],
    )
    .map_err(|e| SqlError::DataFusion(e.into()))?;
    let errors_schema = Arc::new(Schema::new(vec![
        Field::new("stage", DataType::Utf8, false),
        Field::new("unit", DataType::Utf8, false),
        Field::new("file", DataType::Utf8, false),
        Field::new("key", DataType::Utf8, true),
        Field::new("reason", DataType::Utf8, false),
        Field::new("record", DataType::UInt64, true),
        Field::new("offset", DataType::UInt64, true),
    ]));
    let [c0, c1, c2, c3, c4] = e_cols;
    let [n0, n1] = e_nums;
    let errors = RecordBatch::try_new(
        errors_schema,
        vec![
            Arc::new(StringArray::from(c0)),
            Arc::new(StringArray::from(c1)),
            Arc::new(StringArray::from(c2)),
            Arc::new(StringArray::from(c3)),
            Arc::new(StringArray::from(c4)),
            Arc::new(UInt64Array::from(n0)),
            Arc::new(UInt64Array::from(n1)),
        ],
    )
    .map_err(|e| SqlError::DataFusion(e.into()))?;
    let (retrievals, warnings) = retrieval_summaries(root)?;
    Ok(LedgerTables {
        jobs,
        errors,
        retrievals,
        warnings,
    })
}

/// One row per retrieval run, from its `summary.json`; a file that is not a summary is left out
/// with a warning naming it.
fn retrieval_summaries(root: &Root) -> Result<(RecordBatch, Vec<String>), SqlError> {
    use crate::records::retrieval::summaries;
    let all = summaries(root)?;
    let warnings = all.unreadable.iter().map(|e| e.to_string()).collect();
    let runs = all.runs;
    let s = |f: &dyn Fn(&crate::records::retrieval::RetrievalSummary) -> String| -> ArrayRef {
        Arc::new(StringArray::from(runs.iter().map(f).collect::<Vec<_>>()))
    };
    let schema = Arc::new(Schema::new(vec![
        Field::new("run", DataType::Utf8, false),
        Field::new("method", DataType::Utf8, false),
        Field::new("strategy", DataType::Utf8, false),
        Field::new("target", DataType::Utf8, false),
        Field::new("priors", DataType::Utf8, false),
        Field::new("delta", DataType::Float64, false),
        Field::new("k", DataType::UInt64, false),
        Field::new("threshold", DataType::Float64, true),
        Field::new("min_flow", DataType::Float32, false),
        Field::new("model_id", DataType::Utf8, true),
        Field::new("n_prior", DataType::UInt64, true),
        Field::new("n_target", DataType::UInt64, false),
        Field::new("retrieved", DataType::UInt64, false),
        Field::new("eta", DataType::Float32, true),
        Field::new("cut_rule", DataType::Utf8, true),
        Field::new("query_seconds", DataType::Float64, false),
        Field::new("sql", DataType::Utf8, false),
    ]));
    let batch = RecordBatch::try_new(
        schema,
        vec![
            s(&|r| r.run.clone()),
            s(&|r| r.method.name().to_string()),
            s(&|r| r.strategy.name().to_string()),
            s(&|r| r.target.clone()),
            s(&|r| r.priors.join(",")),
            Arc::new(arrow::array::Float64Array::from_iter_values(
                runs.iter().map(|r| r.delta),
            )),
            Arc::new(UInt64Array::from_iter_values(
                runs.iter().map(|r| r.k as u64),
            )),
            Arc::new(arrow::array::Float64Array::from(
                runs.iter().map(|r| r.threshold).collect::<Vec<_>>(),
            )),
            Arc::new(arrow::array::Float32Array::from_iter_values(
                runs.iter().map(|r| r.min_flow),
            )),
            Arc::new(StringArray::from(
                runs.iter().map(|r| r.model_id.clone()).collect::<Vec<_>>(),
            )),
            Arc::new(UInt64Array::from(
                runs.iter().map(|r| r.n_prior).collect::<Vec<_>>(),
            )),
            Arc::new(UInt64Array::from_iter_values(
                runs.iter().map(|r| r.n_target),
            )),
            Arc::new(UInt64Array::from_iter_values(
                runs.iter().map(|r| r.retrieved),
            )),
            Arc::new(arrow::array::Float32Array::from(
                runs.iter().map(|r| r.eta).collect::<Vec<_>>(),
            )),
            Arc::new(StringArray::from(
                runs.iter()
                    .map(|r| {
                        r.cut
                            .get("rule")
                            .and_then(|v| v.as_str().map(str::to_string))
                    })
                    .collect::<Vec<_>>(),
            )),
            Arc::new(arrow::array::Float64Array::from_iter_values(
                runs.iter().map(|r| r.query_seconds),
            )),
            s(&|r| r.sql.clone()),
        ],
    )
    .map_err(|e| SqlError::DataFusion(e.into()))?;
    Ok((batch, warnings))
}

/// The tables read before a session is built (the ledger's and the retrieval summaries), see
/// [`ledger_tables`].
struct LedgerTables {
    jobs: RecordBatch,
    errors: RecordBatch,
    retrievals: RecordBatch,
    /// What was left out of them, and why.
    warnings: Vec<String>,
}

/// A DataFusion session over the root with every table registered (`ledger` from
/// [`ledger_tables`]; synchronous callers use [`open_session`]). Returns the warnings collected
/// while reconciling dataset schemas.
async fn session(
    root: &Root,
    ledger: LedgerTables,
) -> Result<(SessionContext, Vec<String>), SqlError> {
    let mut config = SessionConfig::new().with_information_schema(true);
    // The manifest table reads `retrievals/<run>/manifest.parquet`: files one folder down
    // that are not Hive partitions, which DataFusion skips by default.
    config
        .options_mut()
        .execution
        .listing_table_ignore_subdirectory = false;
    let state = datafusion::execution::SessionStateBuilder::new()
        .with_config(config)
        .with_default_features()
        .with_physical_optimizer_rule(Arc::new(crate::retrieval::terse::TerseListSubqueries))
        .build();
    let ctx = SessionContext::new_with_state(state);
    crate::retrieval::udf::register(&ctx);
    if root.local_path().is_none() {
        let mut base = root.url().clone();
        base.set_path("/");
        ctx.register_object_store(&base, root.object_store());
    }
    let mut warnings =
        register_table(&ctx, root, layout::FRAMES, schema::frame_key_fields()).await?;
    warnings
        .extend(register_table(&ctx, root, layout::EPISODES, schema::episode_key_fields()).await?);
    warnings.extend(register_table(&ctx, root, layout::FLOWS, schema::flow_key_fields()).await?);
    warnings.extend(
        register_partitioned(
            &ctx,
            root,
            layout::EMBEDDINGS,
            layout::EMBEDDINGS,
            &["model", "dataset"],
            schema::embedding_key_fields(),
            Scanner::Vectors,
        )
        .await?,
    );
    warnings.extend(
        register_partitioned(
            &ctx,
            root,
            layout::VAE_LOSS,
            layout::VAE_LOSS,
            &["model"],
            schema::vae_loss_fields(),
            Scanner::Listing,
        )
        .await?,
    );
    warnings.extend(
        register_partitioned(
            &ctx,
            root,
            layout::POLICY_LOSS,
            layout::POLICY_LOSS,
            &["policy"],
            schema::policy_loss_fields(),
            Scanner::Listing,
        )
        .await?,
    );
    warnings.extend(
        register_partitioned(
            &ctx,
            root,
            layout::MANIFEST,
            layout::RETRIEVALS,
            &[],
            schema::manifest_fields(),
            Scanner::Listing,
        )
        .await?,
    );
    let LedgerTables {
        jobs,
        errors,
        retrievals,
        warnings: left_out,
    } = ledger;
    warnings.extend(left_out);
    ctx.register_table(
        "retrievals",
        Arc::new(MemTable::try_new(
            retrievals.schema(),
            vec![vec![retrievals]],
        )?),
    )?;
    ctx.register_table(
        "jobs",
        Arc::new(MemTable::try_new(jobs.schema(), vec![vec![jobs]])?),
    )?;
    ctx.register_table(
        "job_errors",
        Arc::new(MemTable::try_new(errors.schema(), vec![vec![errors]])?),
    )?;
    Ok((ctx, warnings))
}

/// A session over `root` for synchronous callers: the tables read before the session (whose
/// store calls block, so they may not run inside the runtime), then [`session`] on the runtime.
pub fn open_session(root: &Root) -> Result<(SessionContext, Vec<String>), SqlError> {
    let ledger = ledger_tables(root)?;
    crate::store::runtime().block_on(session(root, ledger))
}

/// `s` as an SQL string literal (single quotes doubled).
pub fn literal(s: &str) -> String {
    format!("'{}'", s.replace('\'', "''"))
}

/// Runs one query and collects its result.
pub async fn query(ctx: &SessionContext, sql: &str) -> Result<Vec<RecordBatch>, SqlError> {
    Ok(ctx.sql(sql).await?.collect().await?)
}

/// For the text table only: binary cells (encoded images) as `<N bytes>` instead of pages of
/// hex. Other formats keep the bytes.
fn summarize_binary(col: &ArrayRef) -> ArrayRef {
    use arrow::array::{Array, AsArray, StructArray};
    match col.data_type() {
        DataType::Binary => {
            let b = col.as_binary::<i32>();
            let v: StringArray = (0..b.len())
                .map(|i| {
                    b.is_valid(i)
                        .then(|| format!("<{} bytes>", b.value(i).len()))
                })
                .collect();
            Arc::new(v)
        }
        DataType::Struct(_) => {
            let s = col.as_struct();
            let children: Vec<ArrayRef> = s.columns().iter().map(summarize_binary).collect();
            let fields: Vec<Field> = s
                .fields()
                .iter()
                .zip(&children)
                .map(|(f, c)| Field::new(f.name(), c.data_type().clone(), f.is_nullable()))
                .collect();
            Arc::new(StructArray::new(
                fields.into(),
                children,
                s.nulls().cloned(),
            ))
        }
        _ => Arc::clone(col),
    }
}

fn summarize_batch(b: &RecordBatch) -> Result<RecordBatch, arrow::error::ArrowError> {
    let cols: Vec<ArrayRef> = b.columns().iter().map(summarize_binary).collect();
    let fields: Vec<Field> = b
        .schema()
        .fields()
        .iter()
        .zip(&cols)
        .map(|(f, c)| Field::new(f.name(), c.data_type().clone(), f.is_nullable()))
        .collect();
    RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)
}

/// Formats query results.
pub fn format(batches: &[RecordBatch], format: OutputFormat) -> Result<String, SqlError> {
    let fmt_err = |problem: String| SqlError::Format {
        format: format!("{format:?}").to_lowercase(),
        problem,
    };
    Ok(match format {
        OutputFormat::Parquet => {
            return Err(fmt_err("Parquet is binary: give --out FILE".into()));
        }
        OutputFormat::Table => {
            let readable: Vec<RecordBatch> = batches
                .iter()
                .map(summarize_batch)
                .collect::<Result<_, _>>()
                .map_err(|e| fmt_err(e.to_string()))?;
            arrow::util::pretty::pretty_format_batches(&readable)
                .map_err(|e| fmt_err(e.to_string()))?
                .to_string()
                + "\n"
        }
        OutputFormat::Csv => {
            let mut out = Vec::new();
            {
                let mut w = arrow::csv::WriterBuilder::new()
                    .with_header(true)
                    .build(&mut out);
                for b in batches {
                    w.write(b).map_err(|e| {
                        fmt_err(format!("{e} (select scalar columns, or use --format json)"))
                    })?;
                }
            }
            String::from_utf8(out).map_err(|e| fmt_err(e.to_string()))?
        }
        OutputFormat::Json => {
            let mut w = arrow::json::ArrayWriter::new(Vec::new());
            let refs: Vec<&RecordBatch> = batches.iter().collect();
            w.write_batches(&refs).map_err(|e| fmt_err(e.to_string()))?;
            w.finish().map_err(|e| fmt_err(e.to_string()))?;
            let mut s = String::from_utf8(w.into_inner()).map_err(|e| fmt_err(e.to_string()))?;
            if s.is_empty() {
                s.push_str("[]");
            }
            s + "\n"
        }
        OutputFormat::Ndjson => {
            let mut w = arrow::json::LineDelimitedWriter::new(Vec::new());
            let refs: Vec<&RecordBatch> = batches.iter().collect();
            w.write_batches(&refs).map_err(|e| fmt_err(e.to_string()))?;
            w.finish().map_err(|e| fmt_err(e.to_string()))?;
            String::from_utf8(w.into_inner()).map_err(|e| fmt_err(e.to_string()))?
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::parquet::TableWriter;
    use arrow::array::{FixedSizeListArray, Float32Array, UInt32Array};

    /// Writes one embeddings file of `groups` row groups of `rows` rows, `latent`-wide `z`.
    fn write_embeddings(
        root: &Root,
        model: &str,
        dataset: &str,
        latent: usize,
        rows: usize,
        groups: usize,
    ) {
        let schema = Arc::new(Schema::new_with_metadata(
            schema::embedding_fields(latent),
            schema::table_metadata(layout::EMBEDDINGS),
        ));
        let mut w = TableWriter::create(
            root,
            &layout::embedding_part(model, dataset, "00000"),
            &schema,
        )
        .unwrap();
        for g in 0..groups {
            let n = rows;
            let strings = |v: &str| Arc::new(StringArray::from(vec![v; n])) as ArrayRef;
            let item = Arc::new(Field::new_list_field(DataType::Float32, true));
            let values: Vec<f32> = (0..n * latent)
                .map(|i| ((g * 7919 + i) as f32 * 0.013).sin())
                .collect();
            let z = FixedSizeListArray::try_new(
                item,
                latent as i32,
                Arc::new(Float32Array::from(values)),
                None,
            )
            .unwrap();
            let batch = RecordBatch::try_new(
                schema.clone(),
                vec![
                    strings("train"),
                    Arc::new(StringArray::from_iter_values(
                        (0..n).map(|i| format!("{dataset}#{}", (g * n + i) / 10)),
                    )),
                    Arc::new(UInt32Array::from_iter_values(
                        (0..n).map(|i| ((g * n + i) % 10) as u32),
                    )),
                    strings("image"),
                    Arc::new(UInt32Array::from_iter_values((0..n).map(|_| 2))),
                    Arc::new(Float32Array::from_iter_values(
                        (0..n).map(|i| (i % 5) as f32 * 0.25),
                    )),
                    Arc::new(Float32Array::from_iter_values((0..n).map(|_| 0.1))),
                    strings(model),
                    Arc::new(z),
                ],
            )
            .unwrap();
            w.write_row_group(&batch).unwrap();
        }
        w.commit().unwrap();
    }

    #[test]
    fn the_vector_scan_reads_what_a_listing_table_reads() {
        let dir = tempfile::tempdir().unwrap();
        let root = Root::open(&dir.path().display().to_string()).unwrap();
        // Two models of different widths (the merged `z` is a List), the narrow one written
        // with a dictionary (the fast path declines it), files of one and of three row groups.
        write_embeddings(&root, "m1", "a", 16, 1_000, 3);
        write_embeddings(&root, "m1", "b", 16, 700, 1);
        write_embeddings(&root, "m2", "a", 4, 300, 2);
        let (ctx, _) = open_session(&root).unwrap();
        crate::store::runtime()
            .block_on(register_partitioned(
                &ctx,
                &root,
                "embeddings_listing",
                layout::EMBEDDINGS,
                &["model", "dataset"],
                schema::embedding_key_fields(),
                Scanner::Listing,
            ))
            .unwrap();
        for q in [
            "SELECT * FROM {t} ORDER BY model, dataset, episode_id, step",
            "SELECT dataset, z, step FROM {t} WHERE model = 'm1' AND dataset IN ('a') ORDER BY episode_id, step",
            "SELECT model, count(*) AS n, sum(step) AS s FROM {t} WHERE max_magnitude >= 0.5 GROUP BY model ORDER BY model",
            "SELECT count(*) AS n FROM {t} WHERE model = 'none'",
            "SELECT count(*) AS n FROM {t}",
            "SELECT dataset, count(*) AS n FROM {t} WHERE model = (SELECT max(model) FROM {t}) GROUP BY dataset",
            "SELECT count(*) AS n FROM {t} WHERE model IN (SELECT 'm1') AND dataset <> 'b'",
            "SELECT count(*) AS n FROM {t} WHERE (dataset = 'a' OR model = 'm2') AND max_magnitude >= 0.5",
            "SELECT count(*) AS n FROM {t} WHERE upper(dataset) = 'B' AND model LIKE 'm%'",
            "SELECT dataset, sum(step) AS s FROM {t} WHERE max_magnitude >= 0.5 AND step > 3 AND model = 'm1' GROUP BY dataset ORDER BY dataset",
            "SELECT count(*) AS n FROM (SELECT episode_id FROM {t} WHERE step % 2 = 0 LIMIT 7)",
            "SELECT count(*) AS n FROM {t} WHERE step > 1000000",
        ] {
            let run = |t: &str| {
                let batches = crate::store::runtime().block_on(query(&ctx, &q.replace("{t}", t))).unwrap();
                format(&batches, OutputFormat::Ndjson).unwrap()
            };
            let (fast, listing) = (run("embeddings"), run("embeddings_listing"));
            assert_eq!(fast, listing, "{q}");
            assert!(fast.lines().count() >= 1, "{q} returned no rows");
        }
        // Between scans the table holds no footer: each scan read the ones it needed and let
        // them go.
        let provider = crate::store::runtime()
            .block_on(ctx.table_provider("embeddings"))
            .unwrap();
        let table = (provider.as_ref() as &dyn std::any::Any)
            .downcast_ref::<vector_table::VectorTable>()
            .unwrap();
        assert_eq!(table.files().len(), 3);
        assert!(table.files().iter().all(|f| !f.holds_footer()));
    }

    #[test]
    fn merge_widens_vectors_and_nulls_missing_columns() {
        let a = Arc::new(Schema::new(vec![
            Field::new("state", schema::vector_type(7), false),
            Field::new("only_a", DataType::Int32, false),
        ]));
        let b = Arc::new(Schema::new(vec![
            Field::new("state", schema::vector_type(8), false),
            Field::new("only_a", DataType::Utf8, false),
            Field::new("only_b", DataType::Float32, false),
        ]));
        let (m, w) = merge_schemas(&[("a".into(), a), ("b".into(), b)]);
        assert_eq!(
            m.field_with_name("state").unwrap().data_type(),
            &DataType::List(Arc::new(Field::new_list_field(DataType::Float32, true)))
        );
        assert!(
            m.field_with_name("only_a").is_err(),
            "conflicting column is left out"
        );
        assert!(m.field_with_name("only_b").unwrap().is_nullable());
        assert_eq!(w.len(), 1);
    }
}
