//! `flowret retrieve`: one retrieval run, a readable SQL file run by DataFusion with flowret's
//! vector functions, into `retrievals/<run>/manifest.parquet` and `summary.json`.
//!
//! The SQL is a template (`pipelines/retrieve_*.sql`, compiled in; `--sql FILE` runs a user's
//! copy): `{{name}}` parameters are replaced by SQL literals, the statements run in order, and
//! the last one's rows, checked against the manifest schema (`schemas/manifest.md`), are the
//! manifest. A run is one job unit whose inputs are the files the SQL reads and whose config
//! hash covers the bound SQL text, so re-running an unchanged run is a no-op and any change
//! (new embeddings, another delta, an edited file) redoes it.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{Array, ArrayRef, AsArray, RecordBatch, StringArray};
use arrow::datatypes::{Schema, SchemaRef};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

pub use crate::records::retrieval::{
    manifest_path, summaries, summary_path, AutoRule, Delta, Method, RetrievalSummary, Strategy,
    Unit,
};

use crate::job::{
    InputFingerprint, JobError, OutputFile, Stage, Unit as JobUnit, UnitContext, UnitFailure,
    UnitOutcome, UnitSpec,
};
use crate::model::store as models;
use crate::schema;
use crate::sql;
use crate::store::parquet::TableWriter;
use crate::store::{layout, Root};

/// Stage name, the ledger folder.
pub const STAGE: &str = "retrieve";
/// Bumped when the same SQL and inputs give a different manifest.
pub const RETRIEVE_OUTPUT_VERSION: u32 = 1;
/// DataFusion batch size for a retrieval: 4x its default of 8,192 rows, so the kernel sees
/// larger blocks and the sorts merge fewer runs (measured on `flowret bench retrieve`'s query:
/// 2.95 s at 32,768 rows against 3.1 - 3.2 s at 8,192 and 3.1 s at 65,536).
pub const RETRIEVE_BATCH_ROWS: usize = 32_768;
// The manifest writer cuts the rows on its grid; the query's full batches fill pieces whole and
// are written as they are, not copied.
const _: () =
    assert!(RETRIEVE_BATCH_ROWS.is_multiple_of(crate::store::parquet::ROW_GROUP_PIECE_ROWS));

/// Below this many bytes of buffered rows, a sort in the retrieval's SQL concatenates its
/// partition's batches and sorts them at once instead of sorting each batch and merging the
/// runs (DataFusion's `sort_in_place_threshold_bytes`, default 1 MiB). The methods' sorts lead
/// with a distance, a key that almost never ties, where one comparator sort beats the
/// row-format merge DataFusion prefers for multi-column keys: measured on `flowret bench
/// retrieve`'s last statement (350,000 ranked rows), mean 0.370 s against 0.395 s at the
/// default, eight alternating runs. The rows are held in memory either way; the bound only
/// keeps a much larger sort on DataFusion's own path.
pub const SORT_IN_PLACE_BYTES: usize = 256 << 20;

/// Bytes each of the retrieval's spillable operators (a sort's partition) holds before it
/// writes a sorted run to the scratch folder, to merge the runs at the end: the ranking sort
/// of the manifest's rows then holds at most this much of them per partition, whatever N.
/// Smaller budgets spill more and held no less resident memory on `flowret bench pipeline`'s
/// root at 10^6 prior frames (8 and 16 MiB measured against this). Operators that cannot
/// spill (the hash tables of one row per episode) are not limited.
pub const SPILL_BUDGET_BYTES: usize = 32 << 20;
/// The scratch folder's subfolder DataFusion spills into.
const SPILL_FOLDER: &str = "spill";

/// The object store URL of a run's scratch folder: a local temporary directory, made for each
/// run and removed after it, where the SQL puts tables too large to hold in memory (the
/// built-in files write their one table of a row per prior frame there).
pub const SCRATCH_URL: &str = "scratch://run/";
/// Row groups of the manifest, in pieces of the writer's grid (65,536 rows): the writer holds
/// one row group's encoded columns, so a manifest of any length is written in bounded memory
/// (measured on `flowret bench pipeline` at 10^6 prior frames: 18 MB of the retrieval's peak
/// heap for a 285,000-row manifest written as one row group).
pub const MANIFEST_ROW_GROUP_PIECES: usize = 2;

/// Batches of the last statement that the query may produce ahead of the manifest's encoding:
/// enough that neither side waits on the other's step, each batch held until written.
const LAST_STATEMENT_BATCHES_AHEAD: usize = 2;
/// Delta is bound in parts per million so `ceil(delta * N)` is exact integer arithmetic.
pub const DELTA_SCALE: f64 = 1e6;
/// Manifest columns written without a dictionary: one rank per retrieved row, and distances
/// in the embedding space, which almost never repeat (see
/// [`crate::store::parquet::writer_properties_without_dictionary`]).
pub const MANIFEST_DISTINCT_COLUMNS: &[&str] = &["rank", "distance"];
/// The manifest's zstd level, below the tables' [`crate::store::parquet::ZSTD_LEVEL`]: its
/// pages are mostly dictionary indices, which level 1 packs as tightly in less time (the
/// bench's 352,000-row manifest: 2,980,631 bytes against 2,991,553 at level 3; its last
/// statement, write included, mean 0.295 s against 0.302 s, ten alternating runs).
pub const MANIFEST_ZSTD_LEVEL: i32 = 1;
/// The paper's small-motion threshold (the research code's 1 px on the largest flow).
pub const DEFAULT_MIN_FLOW: f32 = 1.0;
/// The FlowRetrieval SQL.
pub const FLOW_SQL: &str = include_str!("../../pipelines/retrieve_flow.sql");
/// FlowRetrieval's k-NN variant.
pub const FLOW_KNN_SQL: &str = include_str!("../../pipelines/retrieve_flow_knn.sql");
/// ProprioRetrieval.
pub const PROPRIO_SQL: &str = include_str!("../../pipelines/retrieve_proprio.sql");
/// ProprioRetrieval's k-NN variant.
pub const PROPRIO_KNN_SQL: &str = include_str!("../../pipelines/retrieve_proprio_knn.sql");
/// FlowRetrieval cut by the density ratio (`--delta auto`).
pub const FLOW_DENSITY_SQL: &str = include_str!("../../pipelines/retrieve_flow_density.sql");
/// FlowRetrieval cut where the target's held-out demos fall (`--delta auto --auto-rule holdout`).
pub const FLOW_HOLDOUT_SQL: &str = include_str!("../../pipelines/retrieve_flow_holdout.sql");
/// FlowRetrieval of sub-trajectories (`--unit subtrajectory`).
pub const FLOW_SUBTRAJECTORY_SQL: &str =
    include_str!("../../pipelines/retrieve_flow_subtrajectory.sql");
/// Behavior Retrieval.
pub const BR_SQL: &str = include_str!("../../pipelines/retrieve_br.sql");
/// The parts the built-in files include (`{{include NAME}}`), by name relative to
/// `pipelines/`: a user's file copied anywhere finds them here when no file of that name
/// stands beside it.
pub const BUILT_IN_PARTS: &[(&str, &str)] = &[
    (
        "parts/flow_frames.sql",
        include_str!("../../pipelines/parts/flow_frames.sql"),
    ),
    (
        "parts/proprio_frames.sql",
        include_str!("../../pipelines/parts/proprio_frames.sql"),
    ),
    (
        "parts/score_nearest.sql",
        include_str!("../../pipelines/parts/score_nearest.sql"),
    ),
    (
        "parts/cut_top_delta.sql",
        include_str!("../../pipelines/parts/cut_top_delta.sql"),
    ),
    (
        "parts/manifest_ranked.sql",
        include_str!("../../pipelines/parts/manifest_ranked.sql"),
    ),
    (
        "parts/manifest_knn.sql",
        include_str!("../../pipelines/parts/manifest_knn.sql"),
    ),
];
/// Behavior Retrieval's cut on the min-max normalised score (method.md: "e.g. 0.85").
pub const DEFAULT_BR_THRESHOLD: f64 = 0.85;

/// Errors setting up a retrieval run.
#[derive(Debug, thiserror::Error)]
pub enum RetrieveError {
    #[error("{0}")]
    Options(String),
    #[error("{path}: {source}")]
    SqlFile {
        path: String,
        source: std::io::Error,
    },
    #[error("{file}: parameter {{{{{name}}}}} is not one flowret binds ({known})")]
    UnknownParameter {
        file: String,
        name: String,
        known: String,
    },
    #[error(transparent)]
    Compose(#[from] crate::sql::compose::ComposeError),
    #[error(transparent)]
    Model(#[from] models::ModelStoreError),
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
}

/// A retrieval run's parameters: the `flowret retrieve` flags and the keys of `[[retrieve]]`
/// in a pipeline file (one declaration for both).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RetrieveOptions {
    /// The target dataset (the few demos of the new task).
    pub target: String,
    /// Prior datasets to retrieve from (`--prior a b` or repeated).
    pub priors: Vec<String>,
    /// Share of the prior kept by top-delta: the ceil(delta * N) nearest frames, or `auto`
    /// (the cut chosen by --auto-rule; flow top-delta only).
    pub delta: Delta,
    /// The rule `--delta auto` cuts by: density-ratio (keep frames where the target's kernel
    /// density exceeds the prior's) or holdout (as near as 90% of the target's own frames are
    /// to its other demos).
    pub auto_rule: AutoRule,
    pub method: Method,
    pub strategy: Strategy,
    /// What is matched: frames, or the target's segments inside prior episodes (flow top-delta
    /// with a share only). Left out of the run's identity at its default.
    #[serde(skip_serializing_if = "is_frame")]
    pub unit: Unit,
    /// Neighbours per target frame (knn).
    pub k: usize,
    /// Behavior Retrieval's cut: prior frames whose min-max normalised score is at least this
    /// are kept (br only; top-delta is not used).
    pub threshold: f64,
    /// Small-motion filter in px of largest flow (default 1 for flow, 0 = off for proprio
    /// and br).
    pub min_flow: Option<f32>,
    /// The VAE whose embeddings are compared (default: the latest trained of the method's
    /// kind: flow for flow, image-action for br).
    pub model: Option<String>,
    /// Run name, the folder under retrievals/ (default: <method>-<strategy>-<target>;
    /// br-<target> for br).
    pub run: Option<String>,
    /// Run this SQL file instead of the built-in one (copy pipelines/retrieve_*.sql to start).
    pub sql: Option<PathBuf>,
}

impl Default for RetrieveOptions {
    fn default() -> Self {
        RetrieveOptions {
            target: String::new(),
            priors: vec![],
            delta: Delta::Share(0.35),
            auto_rule: AutoRule::DensityRatio,
            method: Method::Flow,
            strategy: Strategy::TopDelta,
            unit: Unit::Frame,
            k: 10,
            threshold: DEFAULT_BR_THRESHOLD,
            min_flow: None,
            model: None,
            run: None,
            sql: None,
        }
    }
}

fn is_frame(unit: &Unit) -> bool {
    *unit == Unit::Frame
}

/// Replaces every `{{name}}` of `template` by its value; unknown names are errors.
pub fn bind(
    template: &str,
    file: &str,
    params: &BTreeMap<&str, String>,
) -> Result<String, RetrieveError> {
    let mut out = String::with_capacity(template.len());
    let mut rest = template;
    while let Some(i) = rest.find("{{") {
        out.push_str(&rest[..i]);
        let after = &rest[i + 2..];
        let Some(j) = after.find("}}") else {
            out.push_str(&rest[i..]);
            rest = "";
            break;
        };
        let name = after[..j].trim();
        // An include that is not a line of its own (a comment naming one) stays text.
        if crate::sql::compose::is_include(name) {
            out.push_str(&rest[i..i + 2 + j + 2]);
            rest = &after[j + 2..];
            continue;
        }
        match params.get(name) {
            Some(v) => out.push_str(v),
            None => {
                return Err(RetrieveError::UnknownParameter {
                    file: file.to_string(),
                    name: name.to_string(),
                    known: params.keys().copied().collect::<Vec<_>>().join(", "),
                })
            }
        }
        rest = &after[j + 2..];
    }
    out.push_str(rest);
    Ok(out)
}

/// `template` (from `source`) with its includes spliced in. A user's file (`user_file`) finds a
/// part beside it first, then among [`BUILT_IN_PARTS`]; a built-in file only among those, so
/// what it runs does not depend on the working folder.
pub fn compose_sql(
    template: &str,
    source: &str,
    user_file: Option<&std::path::Path>,
) -> Result<String, crate::sql::compose::ComposeError> {
    use crate::sql::compose::{compose, Part};
    let beside = user_file.map(|f| f.parent().unwrap_or(std::path::Path::new("")).to_path_buf());
    let resolve = |name: &str| -> Result<Part, String> {
        if let Some(dir) = &beside {
            let path = dir.join(name);
            match std::fs::read_to_string(&path) {
                Ok(text) => {
                    return Ok(Part {
                        text,
                        source: path.display().to_string(),
                    })
                }
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(format!("{}: {e}", path.display()))
                }
                Err(_) => {}
            }
        }
        BUILT_IN_PARTS
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(n, text)| Part {
                text: text.to_string(),
                source: format!("pipelines/{n}"),
            })
            .ok_or_else(|| {
                let known: Vec<&str> = BUILT_IN_PARTS.iter().map(|(n, _)| *n).collect();
                let beside = beside
                    .as_ref()
                    .map(|d| format!("no file {} and ", d.join(name).display()))
                    .unwrap_or_default();
                format!(
                    "{beside}no built-in part of that name ({})",
                    known.join(", ")
                )
            })
    };
    compose(template, source, &resolve)
}

/// A retrieval run as a one-unit job.
pub struct RetrieveStage {
    root: Root,
    opts: RetrieveOptions,
    run: String,
    model_id: Option<String>,
    min_flow: f32,
    sql: String,
    sql_source: String,
    inputs: Vec<InputFingerprint>,
}

impl RetrieveStage {
    /// Checks the options, resolves the model, binds the SQL and lists the inputs.
    pub fn new(root: &Root, opts: &RetrieveOptions) -> Result<Self, RetrieveError> {
        let bad = |m: String| Err(RetrieveError::Options(m));
        if opts.target.is_empty() {
            return bad("--target: a target dataset is required".into());
        }
        if opts.priors.is_empty() {
            return bad("--prior: at least one prior dataset is required".into());
        }
        for d in std::iter::once(&opts.target).chain(&opts.priors) {
            if let Some(problem) = layout::name_problem(d) {
                return bad(format!("{d:?} is not a dataset name: it {problem}"));
            }
        }
        if opts.priors.contains(&opts.target) {
            return bad(format!(
                "{} is both the target and a prior dataset",
                opts.target
            ));
        }
        match opts.delta {
            Delta::Share(d) if !(d > 0.0 && d <= 1.0) => {
                return bad(format!("--delta {d}: must be in (0, 1] or auto"));
            }
            Delta::Auto
                if opts.sql.is_none()
                    && (opts.method != Method::Flow || opts.strategy != Strategy::TopDelta) =>
            {
                return bad(format!(
                    "--delta auto chooses a top-delta cut of FlowRetrieval (--method flow --strategy top-delta), not of --method {} --strategy {}; run your own rule with --sql FILE",
                    opts.method.name(),
                    opts.strategy.name()
                ));
            }
            _ => {}
        }
        if opts.unit == Unit::Subtrajectory
            && opts.sql.is_none()
            && (opts.method != Method::Flow
                || opts.strategy != Strategy::TopDelta
                || opts.delta == Delta::Auto)
        {
            return bad(
                "--unit subtrajectory matches FlowRetrieval's embeddings with a top-delta share (--method flow --strategy top-delta --delta SHARE); run your own with --sql FILE".into(),
            );
        }
        if opts.k == 0 {
            return bad("--k: must be at least 1".into());
        }
        if !(0.0..=1.0).contains(&opts.threshold) {
            return bad(format!("--threshold {}: must be in [0, 1]", opts.threshold));
        }
        if opts.method == Method::Br && opts.strategy == Strategy::Knn && opts.sql.is_none() {
            return bad(
                "--method br has no knn variant (Behavior Retrieval keeps a score cut); use --strategy top-delta or --sql FILE".into(),
            );
        }
        let min_flow = opts.min_flow.unwrap_or(match opts.method {
            Method::Flow => DEFAULT_MIN_FLOW,
            Method::Proprio | Method::Br => 0.0,
        });
        if !(min_flow >= 0.0 && min_flow.is_finite()) {
            return bad(format!(
                "--min-flow {min_flow}: must be a finite number >= 0"
            ));
        }
        let strategy_name = opts.strategy.name();
        let run = opts
            .run
            .clone()
            .unwrap_or_else(|| match (opts.method, opts.delta) {
                // A score cut, not a strategy.
                (Method::Br, _) => format!("br-{}", opts.target),
                (m, Delta::Auto) => {
                    format!("{}-{}-{}", m.name(), opts.auto_rule.name(), opts.target)
                }
                (m, Delta::Share(_)) if opts.unit == Unit::Subtrajectory => {
                    format!("{}-subtrajectory-{}", m.name(), opts.target)
                }
                (m, Delta::Share(_)) => format!("{}-{strategy_name}-{}", m.name(), opts.target),
            });
        if let Some(problem) = layout::name_problem(&run) {
            return bad(format!("--run {run:?}: the run name {problem}"));
        }
        let model_id = match opts.method.input_kind() {
            Some(kind) => Some(models::resolve(root, opts.model.as_deref(), Some(kind))?),
            None => None,
        };
        let (template, source) = match (&opts.sql, opts.method, opts.strategy) {
            (None, Method::Flow, Strategy::TopDelta) if opts.delta == Delta::Auto => {
                match opts.auto_rule {
                    AutoRule::DensityRatio => (
                        FLOW_DENSITY_SQL.to_string(),
                        "pipelines/retrieve_flow_density.sql".into(),
                    ),
                    AutoRule::Holdout => (
                        FLOW_HOLDOUT_SQL.to_string(),
                        "pipelines/retrieve_flow_holdout.sql".into(),
                    ),
                }
            }
            (Some(p), _, _) => (
                std::fs::read_to_string(p).map_err(|source| RetrieveError::SqlFile {
                    path: p.display().to_string(),
                    source,
                })?,
                p.display().to_string(),
            ),
            (None, Method::Flow, Strategy::TopDelta) if opts.unit == Unit::Subtrajectory => (
                FLOW_SUBTRAJECTORY_SQL.to_string(),
                "pipelines/retrieve_flow_subtrajectory.sql".into(),
            ),
            (None, Method::Flow, Strategy::TopDelta) => {
                (FLOW_SQL.to_string(), "pipelines/retrieve_flow.sql".into())
            }
            (None, Method::Flow, Strategy::Knn) => (
                FLOW_KNN_SQL.to_string(),
                "pipelines/retrieve_flow_knn.sql".into(),
            ),
            (None, Method::Proprio, Strategy::TopDelta) => (
                PROPRIO_SQL.to_string(),
                "pipelines/retrieve_proprio.sql".into(),
            ),
            (None, Method::Proprio, Strategy::Knn) => (
                PROPRIO_KNN_SQL.to_string(),
                "pipelines/retrieve_proprio_knn.sql".into(),
            ),
            (None, Method::Br, _) => (BR_SQL.to_string(), "pipelines/retrieve_br.sql".into()),
        };
        let params = BTreeMap::from([
            ("run", sql::literal(&run)),
            ("method", sql::literal(opts.method.name())),
            ("model", sql::literal(model_id.as_deref().unwrap_or(""))),
            ("target", sql::literal(&opts.target)),
            (
                "priors",
                opts.priors
                    .iter()
                    .map(|p| sql::literal(p))
                    .collect::<Vec<_>>()
                    .join(", "),
            ),
            (
                "delta_ppm",
                // `auto` leaves the share to the SQL's rule; a top-delta file run with it keeps
                // nothing rather than a share nobody chose.
                match opts.delta {
                    Delta::Share(d) => format!("{}", (d * DELTA_SCALE).round() as u64),
                    Delta::Auto => "NULL".to_string(),
                },
            ),
            (
                "threshold_ppm",
                format!("{}", (opts.threshold * DELTA_SCALE).round() as u64),
            ),
            ("min_flow", format!("{min_flow:?}")),
            ("k", opts.k.to_string()),
        ]);
        let composed = compose_sql(&template, &source, opts.sql.as_deref())?;
        let sql = bind(&composed, &source, &params)?;
        // The files the SQL reads are the unit's inputs. Every named dataset must have what
        // the method reads: a typo in a prior's name would otherwise retrieve from nothing
        // without a word.
        let mut inputs = Vec::new();
        let at = root.display();
        for d in std::iter::once(&opts.target).chain(&opts.priors) {
            let role = if *d == opts.target { "target" } else { "prior" };
            // (table folder, the error when it has no file for `d`: `None` if optional).
            let mut tables = vec![(
                layout::FRAMES.to_string(),
                Some(format!("{at}: no data for {role} dataset {d}")),
            )];
            let flows_required = opts.method != Method::Flow;
            match &model_id {
                Some(m) => tables.extend([
                    (
                        layout::FLOWS.to_string(),
                        flows_required.then(|| format!(
                            "{at}: {role} dataset {d} has no flows (run flowret flow): the method takes each frame's window from them"
                        )),
                    ),
                    (
                        format!("{}/model={m}", layout::EMBEDDINGS),
                        Some(format!(
                            "{at}: model {m} has no embeddings of {role} dataset {d} (run flowret embed --model {m})"
                        )),
                    ),
                ]),
                None => tables.push((
                    layout::FLOWS.to_string(),
                    Some(format!(
                        "{at}: {role} dataset {d} has no flows (run flowret flow): ProprioRetrieval takes k from them"
                    )),
                )),
            }
            for (folder, missing) in tables {
                let before = inputs.len();
                for o in root.list(&format!("{folder}/dataset={d}"))? {
                    if layout::is_table_file(o.rel.rsplit('/').next().unwrap_or("")) {
                        inputs.push(InputFingerprint {
                            path: o.rel,
                            size: o.size,
                            version: o.version,
                        });
                    }
                }
                if let Some(message) = missing.filter(|_| inputs.len() == before) {
                    return bad(message);
                }
            }
        }
        Ok(RetrieveStage {
            root: root.clone(),
            opts: opts.clone(),
            run,
            model_id,
            min_flow,
            sql,
            sql_source: source,
            inputs,
        })
    }

    /// The run's name (its folder under `retrievals/`).
    pub fn run_name(&self) -> &str {
        &self.run
    }

    /// The bound SQL text.
    pub fn sql(&self) -> &str {
        &self.sql
    }

    /// Runs the SQL's statements in order and hands the last one's batches to `rows` as they
    /// come; returns what the SQL reported beside its rows (N when the SQL reports it or its
    /// `prior_frames` view can count it, and the cut) and each statement's seconds.
    async fn query(
        &self,
        ctx: &datafusion::prelude::SessionContext,
        mut rows: impl FnMut(&RecordBatch) -> Result<(), String>,
    ) -> Result<(Reported, Vec<f64>), String> {
        // The job's thread count bounds the query: as many DataFusion partitions, and the
        // kernel on a pool of that size rather than rayon's global one. (This future is driven
        // by `block_on` on the engine's worker, so the current pool is the job's.)
        let threads = rayon::current_num_threads();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| e.to_string())?;
        crate::retrieval::udf::register_with_pool(ctx, Some(Arc::new(pool)));
        // Dropped (and the folder removed) when the query returns, whatever its outcome.
        let scratch = crate::store::temp::temp_folder("retrieve").map_err(|e| {
            format!(
                "a scratch folder under {}: {e}",
                std::env::temp_dir().display()
            )
        })?;
        let scratch_store = object_store::local::LocalFileSystem::new_with_prefix(scratch.path())
            .map_err(|e| format!("{}: {e}", scratch.path().display()))?;
        let scratch_url = url::Url::parse(SCRATCH_URL).map_err(|e| e.to_string())?;
        ctx.register_object_store(&scratch_url, Arc::new(scratch_store));
        // Sorts beyond the budget spill their sorted runs into the scratch folder.
        let ctx = &crate::sql::spill_budget::with_spill_budget(
            ctx,
            scratch.path().join(SPILL_FOLDER),
            SPILL_BUDGET_BYTES,
        )
        .map_err(|e| e.to_string())?;
        for setting in [
            format!("datafusion.execution.target_partitions = {threads}"),
            format!("datafusion.execution.batch_size = {RETRIEVE_BATCH_ROWS}"),
            format!("datafusion.execution.sort_in_place_threshold_bytes = {SORT_IN_PLACE_BYTES}"),
        ] {
            ctx.sql(&format!("SET {setting}"))
                .await
                .map_err(|e| e.to_string())?;
        }
        let statements = datafusion::sql::parser::DFParser::parse_sql(&self.sql)
            .map_err(|e| format!("{}: {e}", self.sql_source))?;
        let n = statements.len();
        // N as the last statement's rows report it (the largest value of their column).
        let mut reported: Option<u64> = None;
        // The cut as the first row reports it.
        let mut cut: Option<BTreeMap<String, serde_json::Value>> = None;
        let mut seconds = Vec::with_capacity(n);
        for (i, st) in statements.into_iter().enumerate() {
            let at = |e: datafusion::error::DataFusionError| {
                format!("{}: statement {} of {n}: {e}", self.sql_source, i + 1)
            };
            let t = Instant::now();
            let plan = ctx.state().statement_to_plan(st).await.map_err(at)?;
            let df = ctx.execute_logical_plan(plan).await.map_err(at)?;
            if i + 1 < n {
                df.collect().await.map_err(at)?;
                seconds.push(t.elapsed().as_secs_f64());
                continue;
            }
            // The plan's last operators (the final merge, the joins it pulls) run on a task
            // of their own, so the caller's work on one batch (the manifest's encoding)
            // overlaps the query making the next, instead of both taking turns on this thread.
            let mut stream = df.execute_stream().await.map_err(at)?;
            let (tx, mut rx) = tokio::sync::mpsc::channel(LAST_STATEMENT_BATCHES_AHEAD);
            let producer = tokio::spawn(async move {
                use futures::StreamExt;
                while let Some(batch) = stream.next().await {
                    if tx.send(batch).await.is_err() {
                        break; // the consumer failed and stopped listening
                    }
                }
            });
            let mut consumed = Ok(());
            while let Some(batch) = rx.recv().await {
                consumed = batch.map_err(at).and_then(|batch| {
                    reported = reported.max(reported_n_prior(&batch)?);
                    if cut.is_none() && batch.num_rows() > 0 {
                        cut = Some(reported_cut(&batch)?);
                    }
                    rows(&batch)
                });
                if consumed.is_err() {
                    break;
                }
            }
            drop(rx);
            producer
                .await
                .map_err(|e| format!("{}: {e}", self.sql_source))?;
            consumed?;
            seconds.push(t.elapsed().as_secs_f64());
        }
        let count = |view: &'static str| {
            let ctx = ctx.clone();
            async move {
                if !ctx.table_exist(view).unwrap_or(false) {
                    return Ok(None);
                }
                let b = sql::query(&ctx, &format!("SELECT count(*) FROM {view}"))
                    .await
                    .map_err(|e| e.to_string())?;
                Ok::<_, String>(b.first().and_then(|b| {
                    b.column(0)
                        .as_primitive_opt::<arrow::datatypes::Int64Type>()
                        .map(|c| c.value(0) as u64)
                }))
            }
        };
        // N comes with the rows when the SQL reports it (the built-in top-delta files carry
        // `n_prior`, the count their window already made); otherwise count the candidates
        // again.
        let n_prior = match reported {
            Some(n) => Some(n),
            None => count("prior_frames").await?,
        };
        Ok((
            Reported {
                n_prior,
                cut: cut.unwrap_or_default(),
            },
            seconds,
        ))
    }

    /// One batch of the last statement's rows as the manifest schema: columns by name, cast
    /// to their canonical types; `run` and `method` are flowret's own. `first_row` is the
    /// batch's first row's place in the whole result, so an error names the row by it.
    fn conform_batch(
        &self,
        schema: &SchemaRef,
        batch: &RecordBatch,
        first_row: usize,
    ) -> Result<RecordBatch, String> {
        let rows = batch.num_rows();
        let mut cols: Vec<ArrayRef> = Vec::new();
        for f in schema.fields() {
            let col: ArrayRef = match f.name().as_str() {
                "run" => Arc::new(StringArray::from(vec![self.run.as_str(); rows])),
                "method" => Arc::new(StringArray::from(vec![self.opts.method.name(); rows])),
                // A hard cut's SQL need not say so: every row weighs 1.
                "weight" if batch.column_by_name("weight").is_none() => {
                    Arc::new(arrow::array::Float64Array::from(vec![1.0; rows]))
                }
                name => {
                    let c = batch.column_by_name(name).ok_or_else(|| {
                        format!(
                            "{}: the last statement has no column {name:?} (schemas/manifest.md lists the manifest's columns)",
                            self.sql_source
                        )
                    })?;
                    let c = arrow::compute::cast(c, f.data_type())
                        .map_err(|e| format!("{}: column {name:?}: {e}", self.sql_source))?;
                    if !f.is_nullable() && c.null_count() > 0 {
                        let row = (0..rows).find(|&i| c.is_null(i)).unwrap_or(0);
                        // The built-in files outer-join the episodes, so a frame that no
                        // ingested episode holds reaches here with no length.
                        let hint = if name == "episode_len" {
                            ": no episode in the root's `episodes` table holds this frame"
                        } else {
                            ""
                        };
                        return Err(format!(
                            "{}: column {name:?} is NULL in row {} ({}){hint}",
                            self.sql_source,
                            first_row + row,
                            frame_key_at(batch, row)
                        ));
                    }
                    c
                }
            };
            cols.push(col);
        }
        let role = cols[schema.index_of("role").expect("manifest has a role")].as_string::<i32>();
        if let Some(i) = (0..rows).find(|&i| !matches!(role.value(i), "target" | "retrieved")) {
            return Err(format!(
                "{}: row {} has role {:?}; roles are 'target' and 'retrieved'",
                self.sql_source,
                first_row + i,
                role.value(i)
            ));
        }
        RecordBatch::try_new(schema.clone(), cols).map_err(|e| e.to_string())
    }

    fn summarize(&self, tally: ManifestTally, reported: Reported) -> RetrievalSummary {
        let ManifestTally {
            n_target,
            retrieved,
            eta,
            per_dataset: per,
        } = tally;
        let Reported { n_prior, mut cut } = reported;
        let delta = match self.opts.delta {
            Delta::Share(d) => d,
            Delta::Auto => n_prior.map_or(0.0, |n| retrieved as f64 / n.max(1) as f64),
        };
        if self.opts.delta == Delta::Auto {
            // The SQL's own values first (the holdout rule's eta is its threshold; the largest
            // distance kept may lie under it).
            cut.entry("delta".into())
                .or_insert_with(|| serde_json::json!(delta));
            cut.entry("eta".into())
                .or_insert_with(|| serde_json::json!(eta));
        }
        RetrievalSummary {
            run: self.run.clone(),
            method: self.opts.method,
            strategy: self.opts.strategy,
            target: self.opts.target.clone(),
            priors: self.opts.priors.clone(),
            delta,
            k: self.opts.k,
            threshold: (self.opts.method == Method::Br).then_some(self.opts.threshold),
            min_flow: self.min_flow,
            model_id: self.model_id.clone(),
            n_prior,
            n_target,
            retrieved,
            eta,
            cut,
            retrieved_per_dataset: per,
            sql: self.sql.clone(),
            sql_source: self.sql_source.clone(),
            query_seconds: 0.0,
            write_seconds: 0.0,
            statement_seconds: Vec::new(),
        }
    }
}

/// The summary's counts over the manifest's rows, taken one conformed batch at a time.
#[derive(Debug, Default)]
struct ManifestTally {
    n_target: u64,
    retrieved: u64,
    /// The largest retrieved distance.
    eta: Option<f32>,
    per_dataset: BTreeMap<String, u64>,
}

impl ManifestTally {
    /// Counts one batch in the manifest's own schema (`conform_batch`'s output).
    fn add(&mut self, batch: &RecordBatch) {
        let col = |name: &str| batch.column_by_name(name).expect("manifest column");
        let role = col("role").as_string::<i32>();
        let dataset = col("dataset").as_string::<i32>();
        let distance = col("distance").as_primitive::<arrow::datatypes::Float32Type>();
        for i in 0..batch.num_rows() {
            match role.value(i) {
                "target" => self.n_target += 1,
                "retrieved" => {
                    self.retrieved += 1;
                    // Counted under a borrowed name; a dataset's first row allocates its own.
                    match self.per_dataset.get_mut(dataset.value(i)) {
                        Some(n) => *n += 1,
                        None => {
                            self.per_dataset.insert(dataset.value(i).to_string(), 1);
                        }
                    }
                    if distance.is_valid(i) {
                        let d = distance.value(i);
                        self.eta = Some(self.eta.map_or(d, |e| e.max(d)));
                    }
                }
                _ => {}
            }
        }
    }
}

/// Row `row`'s frame key (`dataset/split/episode_id step N`), as far as `batch` has its columns.
fn frame_key_at(batch: &RecordBatch, row: usize) -> String {
    let text = |name: &str| {
        batch
            .column_by_name(name)
            .and_then(|c| arrow::util::display::array_value_to_string(c, row).ok())
            .unwrap_or_else(|| "?".into())
    };
    format!(
        "{}/{}/{} step {}",
        text("dataset"),
        text("split"),
        text("episode_id"),
        text("step")
    )
}

/// What the SQL reports beside the manifest's rows.
#[derive(Debug, Default)]
struct Reported {
    /// N: the optional `n_prior` column, else a count of the `prior_frames` view.
    n_prior: Option<u64>,
    /// The `cut_*` columns of the first row, by name without the prefix.
    cut: BTreeMap<String, serde_json::Value>,
}

/// Prefix of the last statement's columns that describe the cut for the summary.
pub const CUT_COLUMN_PREFIX: &str = "cut_";

/// The first row's `cut_*` columns as JSON values (numbers, text, or null).
fn reported_cut(batch: &RecordBatch) -> Result<BTreeMap<String, serde_json::Value>, String> {
    use arrow::datatypes::DataType;
    let mut out = BTreeMap::new();
    for (f, c) in batch.schema().fields().iter().zip(batch.columns()) {
        let Some(key) = f.name().strip_prefix(CUT_COLUMN_PREFIX) else {
            continue;
        };
        let value = if c.is_null(0) {
            serde_json::Value::Null
        } else if f.data_type().is_numeric() {
            let v = arrow::compute::cast(&c.slice(0, 1), &DataType::Float64)
                .map_err(|e| format!("column {:?}: {e}", f.name()))?;
            serde_json::json!(v.as_primitive::<arrow::datatypes::Float64Type>().value(0))
        } else {
            let v = arrow::compute::cast(&c.slice(0, 1), &DataType::Utf8)
                .map_err(|e| format!("column {:?}: {e}", f.name()))?;
            serde_json::json!(v.as_string::<i32>().value(0))
        };
        out.insert(key.to_string(), value);
    }
    Ok(out)
}

/// The largest value of a result batch's optional `n_prior` column (`None` when it has none
/// or only NULLs).
fn reported_n_prior(batch: &RecordBatch) -> Result<Option<u64>, String> {
    let Some(c) = batch.column_by_name("n_prior") else {
        return Ok(None);
    };
    let c = arrow::compute::cast(c, &arrow::datatypes::DataType::UInt64)
        .map_err(|e| format!("column \"n_prior\": {e}"))?;
    Ok(arrow::compute::max(
        c.as_primitive::<arrow::datatypes::UInt64Type>(),
    ))
}

/// The manifest's schema with flowret's table metadata.
pub fn manifest_schema() -> SchemaRef {
    Arc::new(Schema::new_with_metadata(
        schema::manifest_fields(),
        schema::table_metadata(layout::MANIFEST),
    ))
}

impl Stage for RetrieveStage {
    type Work<'a> = ();

    fn name(&self) -> &str {
        STAGE
    }

    fn scope(&self) -> String {
        self.run.clone()
    }

    fn units(&self) -> Result<Vec<JobUnit<()>>, JobError> {
        let config_hash = hex::encode(Sha256::digest(
            format!("{RETRIEVE_OUTPUT_VERSION}\u{1f}{}", self.sql).as_bytes(),
        ));
        let spec = UnitSpec {
            id: self.run.clone(),
            inputs: self.inputs.clone(),
            config_hash,
        };
        Ok(vec![JobUnit { spec, work: () }])
    }

    fn run_unit(&self, _work: &(), ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        let t = Instant::now();
        // The query's batches are built and dropped on different threads.
        crate::store::resident::return_large_frees();
        let (session, _warnings) = sql::open_session(&self.root).map_err(UnitFailure::failed)?;
        let rel = manifest_path(&self.run);
        let schema = manifest_schema();
        let props = crate::store::parquet::writer_properties_without_dictionary(
            &schema,
            MANIFEST_DISTINCT_COLUMNS,
        )
        .into_builder()
        .set_compression(crate::store::parquet::zstd(MANIFEST_ZSTD_LEVEL))
        .build();
        // The manifest's row groups are encoded as the query's rows come (its staged file is
        // dropped, and nothing written, if the query or a row fails).
        let mut writer = TableWriter::create_with(&self.root, &rel, &schema, props)
            .map_err(UnitFailure::failed)?;
        // The summary's counts are taken as the rows pass: the manifest is not held.
        let mut tally = ManifestTally::default();
        let mut group = writer.row_groups_of(MANIFEST_ROW_GROUP_PIECES);
        let mut first_row = 0;
        let (reported, statement_seconds) =
            crate::store::runtime().block_on(self.query(&session, |batch| {
                let rows = self.conform_batch(&schema, batch, first_row)?;
                first_row += batch.num_rows();
                group.push(&rows).map_err(|e| e.to_string())?;
                tally.add(&rows);
                Ok(())
            }))?;
        if self.opts.delta == Delta::Auto
            && self.opts.auto_rule == AutoRule::Holdout
            && reported.cut.get("eta").is_some_and(|v| v.is_null())
        {
            // Nothing written: the staged manifest is dropped with the writer.
            return Err(format!(
                "{}: the holdout rule found no held-out target frames: it needs the target's frames in at least two episodes (use --auto-rule density-ratio or a fixed --delta)",
                self.sql_source
            )
            .into());
        }
        group.finish().map_err(UnitFailure::failed)?;
        let query_seconds = t.elapsed().as_secs_f64();
        if ctx.aborted() {
            return Err(UnitFailure::Aborted);
        }
        let t = Instant::now();
        let (rows, bytes) = writer.commit().map_err(UnitFailure::failed)?;
        let mut summary = self.summarize(tally, reported);
        summary.query_seconds = query_seconds;
        summary.statement_seconds = statement_seconds;
        summary.write_seconds = t.elapsed().as_secs_f64();
        let json = serde_json::to_vec_pretty(&summary).map_err(UnitFailure::failed)?;
        let summary_rel = summary_path(&self.run);
        let summary_bytes = json.len() as u64;
        self.root
            .write(&summary_rel, json.into())
            .map_err(UnitFailure::failed)?;
        ctx.add_rows(rows);
        Ok(UnitOutcome {
            outputs: vec![
                OutputFile {
                    path: rel,
                    rows,
                    bytes,
                },
                OutputFile {
                    path: summary_rel,
                    rows: 1,
                    bytes: summary_bytes,
                },
            ],
            rows,
            quarantined: vec![],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binding_quotes_literals_and_refuses_unknown_names() {
        let p = BTreeMap::from([("target", sql::literal("o'brien")), ("k", "3".to_string())]);
        assert_eq!(
            bind("a {{target}} b {{ k }}", "f.sql", &p).unwrap(),
            "a 'o''brien' b 3"
        );
        let e = bind("{{nope}}", "f.sql", &p).unwrap_err().to_string();
        assert!(e.contains("f.sql: parameter {{nope}}"), "{e}");
    }

    #[test]
    fn built_in_sql_uses_only_bound_parameters() {
        let names = [
            "run",
            "method",
            "model",
            "target",
            "priors",
            "delta_ppm",
            "threshold_ppm",
            "min_flow",
            "k",
        ];
        let p: BTreeMap<&str, String> = names.iter().map(|n| (*n, "1".to_string())).collect();
        for sql in [
            FLOW_SQL,
            FLOW_KNN_SQL,
            FLOW_DENSITY_SQL,
            FLOW_HOLDOUT_SQL,
            FLOW_SUBTRAJECTORY_SQL,
            PROPRIO_SQL,
            PROPRIO_KNN_SQL,
            BR_SQL,
        ] {
            let composed = compose_sql(sql, "built-in", None).unwrap();
            assert!(!composed
                .lines()
                .any(|l| crate::sql::compose::included_name(l).is_some()));
            let bound = bind(&composed, "built-in", &p).unwrap();
            datafusion::sql::parser::DFParser::parse_sql(&bound).unwrap();
        }
        // Every built-in part is used by some built-in file.
        for (name, _) in BUILT_IN_PARTS {
            let line = format!("{{{{include {name}}}}}");
            assert!(
                [
                    FLOW_SQL,
                    FLOW_KNN_SQL,
                    FLOW_DENSITY_SQL,
                    FLOW_HOLDOUT_SQL,
                    PROPRIO_SQL,
                    PROPRIO_KNN_SQL
                ]
                .iter()
                .any(|f| f.lines().any(|l| l.trim() == line)),
                "{name} is included by no built-in file"
            );
        }
    }

    #[test]
    fn a_user_file_finds_a_part_beside_it_before_the_built_in_one() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("parts")).unwrap();
        std::fs::write(
            dir.path().join("parts/cut_top_delta.sql"),
            "SELECT 'mine';\n",
        )
        .unwrap();
        let file = dir.path().join("mine.sql");
        let text = "{{include parts/cut_top_delta.sql}}\n{{include parts/flow_frames.sql}}\n";
        let out = compose_sql(text, "mine.sql", Some(&file)).unwrap();
        assert!(out.starts_with("SELECT 'mine';\n"), "{out}");
        assert!(out.contains("CREATE VIEW target_frames"), "{out}");
        let e = compose_sql("{{include parts/nope.sql}}\n", "mine.sql", Some(&file)).unwrap_err();
        let e = e.to_string();
        assert!(
            e.contains("mine.sql, line 1")
                && e.contains("nope.sql")
                && e.contains("parts/flow_frames.sql"),
            "{e}"
        );
    }
}
