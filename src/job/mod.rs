//! The job engine every stage runs on: deterministic units, skip-if-done, atomic commits,
//! sharding across workers, quarantine of bad input, bounded parallelism and progress.
//!
//! A stage lists its units (sorted, each with input fingerprints and a config hash) and runs
//! one unit at a time per worker thread; the engine decides which units this worker owns and
//! which are already done, runs the rest on a rayon pool, and writes each unit's ledger record
//! after its outputs are committed. A process killed at any instant loses at most the units in
//! flight; the next run redoes exactly those.

pub mod ledger;
pub mod progress;
pub mod shard;

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use serde::Serialize;

use crate::store::{layout, Root, StoreError};
pub use ledger::{InputFingerprint, LedgerRecord, OutputFile, Quarantined, UnitStatus};
pub use shard::ShardSpec;

crate::choice_enum! {
    /// What to do with a bad record or episode.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
    #[serde(rename_all = "lowercase")]
    pub enum OnError {
        /// Quarantine it into `_jobs/<stage>/errors.jsonl` and keep going.
        Skip = "skip",
        /// Stop the job with the error and a non-zero exit.
        Fail = "fail",
    }
    default Skip;
}

/// One unit of work as a stage lists it.
#[derive(Debug, Clone)]
pub struct UnitSpec {
    /// Stable id, also the ledger file name (may contain `/`).
    pub id: String,
    pub inputs: Vec<InputFingerprint>,
    pub config_hash: String,
}

/// What a finished unit reports.
#[derive(Debug, Clone, Default)]
pub struct UnitOutcome {
    pub outputs: Vec<OutputFile>,
    pub rows: u64,
    pub quarantined: Vec<Quarantined>,
}

/// Why a unit did not finish.
#[derive(Debug, thiserror::Error)]
pub enum UnitFailure {
    /// Another unit failed under `--on-error fail`; this one stopped without committing.
    #[error("aborted")]
    Aborted,
    /// The unit failed with this error (the stage's own, with its context: file, record,
    /// offset); nothing of it was committed. The ledger and the summary keep its message.
    #[error("{0}")]
    Failed(Box<dyn std::error::Error + Send + Sync>),
}

impl UnitFailure {
    /// The unit failed with `error` (a typed error, or a message).
    pub fn failed(error: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> Self {
        UnitFailure::Failed(error.into())
    }
}

/// A unit's error message: the unit failed (lets units use `?` on `String` errors).
impl From<String> for UnitFailure {
    fn from(message: String) -> Self {
        UnitFailure::failed(message)
    }
}

/// Passed to a running unit: the error policy and the abort flag it must poll.
pub struct UnitContext<'a> {
    pub on_error: OnError,
    abort: &'a AtomicBool,
    progress: &'a progress::Progress,
}

impl UnitContext<'_> {
    /// True once another unit has failed under `--on-error fail`.
    pub fn aborted(&self) -> bool {
        self.abort.load(Ordering::Relaxed)
    }

    /// Reports rows produced, for the progress bar.
    pub fn add_rows(&self, rows: u64) {
        self.progress.add_rows(rows);
    }
}

/// One unit of a stage's job: what the ledger knows of it, and what the stage runs it on.
#[derive(Debug, Clone)]
pub struct Unit<W> {
    /// Its id, inputs and configuration, as the ledger records them.
    pub spec: UnitSpec,
    /// What the stage runs the unit on (a shard, a file, borrowed from the stage; `()` for a
    /// stage of one unit).
    pub work: W,
}

/// A stage: lists its units and runs one.
pub trait Stage: Sync {
    /// What a unit runs on, borrowed from the stage.
    type Work<'a>: Sync
    where
        Self: 'a;
    /// Stage name, the ledger folder (`ingest`, `flow`, ...).
    fn name(&self) -> &str;
    /// Scope of this run's plan (e.g. the dataset), so plans of different scopes coexist.
    fn scope(&self) -> String;
    /// Every unit of the job, sorted by id.
    fn units(&self) -> Result<Vec<Unit<Self::Work<'_>>>, JobError>;
    /// Runs one unit on its work: commits its outputs, then returns what it wrote.
    fn run_unit(
        &self,
        work: &Self::Work<'_>,
        ctx: &UnitContext,
    ) -> Result<UnitOutcome, UnitFailure>;
}

/// How to run a job.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    pub shard: ShardSpec,
    pub on_error: OnError,
    /// Worker threads; `None` uses every core.
    pub threads: Option<usize>,
    /// Draw a progress bar (only ever on a terminal).
    pub progress: bool,
}

/// What a run did, printed by the CLI (`--json` for scripts).
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct RunSummary {
    pub stage: String,
    pub scope: String,
    pub shard: String,
    /// Units in the whole job.
    pub units_total: usize,
    /// Units this worker owns.
    pub units_owned: usize,
    /// Owned units already done with matching fingerprints.
    pub units_skipped: usize,
    /// Units run now.
    pub units_run: usize,
    pub units_failed: usize,
    /// Owned units another worker finished while this one ran: skipped before starting, or
    /// run here too with that worker's record kept (their outputs are the same bytes).
    pub units_done_by_others: usize,
    /// Rows written by the units run now.
    pub rows_written: u64,
    /// Records quarantined by the units run now.
    pub quarantined: usize,
    /// Units run now, by id.
    pub ran: Vec<String>,
    /// The first failed unit's error, when a unit failed (all of them are in the ledger and in
    /// `_jobs/<stage>/errors.jsonl`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_failure: Option<String>,
    pub seconds: f64,
}

/// What one worker of a sharded run last did, kept at
/// `_jobs/<stage>/_workers/<scope>/_shard-<index>-of-<count>.json`: written when it starts and again
/// when it finishes, so `status` tells finished, running (or killed) and unstarted shard
/// indices apart from a few small objects. Ledger metadata, never part of a data row.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct WorkerMarker {
    pub index: u32,
    pub count: u32,
    pub started_unix_ms: u64,
    /// Units this worker found to do when it started.
    pub units_pending: usize,
    /// The run's summary once it finished; `None` while it runs (or if it was killed).
    pub finished: Option<RunSummary>,
}

/// Errors of the engine itself.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Ledger(#[from] ledger::LedgerError),
    /// The stage could not list its units.
    #[error("{0}")]
    Plan(String),
    /// A unit failed under `--on-error fail`.
    #[error("{stage} failed (--on-error fail): {message}")]
    UnitFailed { stage: String, message: String },
    #[error("cannot start {threads} worker threads: {message}")]
    Threads { threads: usize, message: String },
}

impl LedgerRecord {
    /// True when this record says `unit` is done for its current inputs and configuration
    /// (whether the outputs are still there is the caller's check).
    fn is_done_for(&self, unit: &UnitSpec) -> bool {
        self.status == UnitStatus::Done
            && self.inputs == unit.inputs
            && self.config_hash == unit.config_hash
    }

    /// The record of a finished unit; `None` for a unit aborted before it finished, which
    /// leaves no trace and simply runs next time.
    fn for_outcome(
        stage: &str,
        unit: &UnitSpec,
        outcome: &Result<UnitOutcome, UnitFailure>,
    ) -> Option<Self> {
        let (status, done, error) = match outcome {
            Ok(o) => (UnitStatus::Done, o.clone(), None),
            Err(UnitFailure::Failed(msg)) => (
                UnitStatus::Failed,
                UnitOutcome::default(),
                Some(msg.to_string()),
            ),
            Err(UnitFailure::Aborted) => return None,
        };
        Some(LedgerRecord {
            stage: stage.to_string(),
            unit: unit.id.clone(),
            status,
            inputs: unit.inputs.clone(),
            config_hash: unit.config_hash.clone(),
            outputs: done.outputs,
            rows: done.rows,
            quarantined: done.quarantined,
            error,
            flowret_version: env!("CARGO_PKG_VERSION").into(),
            finished_unix_ms: now_ms(),
        })
    }
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// A unit is done when its record says so for the same inputs and config, and every output
/// it recorded is still there with the recorded size (an output lost to a power cut without
/// `--fsync`, or deleted by hand, makes the unit run again).
fn is_done(rec: Option<&LedgerRecord>, unit: &UnitSpec, present: &HashMap<String, u64>) -> bool {
    matches!(rec, Some(r) if r.is_done_for(unit)
        && r.outputs.iter().all(|o| present.get(&o.path) == Some(&o.bytes)))
}

/// Sizes of the objects under every folder the records' outputs live in, one listing each.
fn output_sizes(root: &Root, records: &[LedgerRecord]) -> Result<HashMap<String, u64>, StoreError> {
    let mut dirs: Vec<&str> = records
        .iter()
        .flat_map(|r| r.outputs.iter())
        .filter_map(|o| o.path.rsplit_once('/').map(|(d, _)| d))
        .collect();
    dirs.sort();
    dirs.dedup();
    let mut sizes = HashMap::new();
    for d in dirs {
        sizes.extend(root.list(d)?.into_iter().map(|o| (o.rel, o.size)));
    }
    Ok(sizes)
}

fn write_marker(root: &Root, rel: &str, marker: &WorkerMarker) -> Result<(), StoreError> {
    let json = serde_json::to_vec_pretty(marker).expect("worker markers serialize");
    root.write(rel, json.into())
}

/// Runs `stage` to completion for this worker's shard.
pub fn run<S: Stage>(root: &Root, stage: &S, opts: &RunOptions) -> Result<RunSummary, JobError> {
    let started = Instant::now();
    let name = stage.name().to_string();
    let units = stage.units()?;
    root.remove_dead_staging("")?;
    let plan = ledger::Plan {
        stage: name.clone(),
        scope: stage.scope(),
        units: units.iter().map(|u| u.spec.id.clone()).collect(),
    };
    root.write(
        &layout::ledger_plan(&name, &plan.scope),
        serde_json::to_vec_pretty(&plan)
            .expect("plan serializes")
            .into(),
    )?;

    let started_unix_ms = now_ms();
    let existing = ledger::read_records(root, &name)?;
    let present = output_sizes(root, &existing)?;
    let by_unit: HashMap<&str, &LedgerRecord> =
        existing.iter().map(|r| (r.unit.as_str(), r)).collect();
    let owned: Vec<&Unit<S::Work<'_>>> = units
        .iter()
        .enumerate()
        .filter(|(i, _)| opts.shard.owns(*i))
        .map(|(_, u)| u)
        .collect();
    let pending: Vec<&Unit<S::Work<'_>>> = owned
        .iter()
        .copied()
        .filter(|u| !is_done(by_unit.get(u.spec.id.as_str()).copied(), &u.spec, &present))
        .collect();

    let marker_rel = layout::ledger_worker(&name, &plan.scope, opts.shard.index, opts.shard.count);
    let mut marker = WorkerMarker {
        index: opts.shard.index,
        count: opts.shard.count,
        started_unix_ms,
        units_pending: pending.len(),
        finished: None,
    };
    write_marker(root, &marker_rel, &marker)?;

    let threads = opts.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("flowret-{i}"))
        .build()
        .map_err(|e| JobError::Threads {
            threads,
            message: e.to_string(),
        })?;
    let abort = AtomicBool::new(false);
    let bar = progress::Progress::new(&name, pending.len() as u64, opts.progress);
    let results: Mutex<Vec<(String, Result<UnitOutcome, UnitFailure>)>> = Mutex::new(Vec::new());
    let write_errors: Mutex<Vec<ledger::LedgerError>> = Mutex::new(Vec::new());
    let done_elsewhere = std::sync::atomic::AtomicUsize::new(0);
    pool.install(|| {
        use rayon::prelude::*;
        pending.par_iter().with_max_len(1).for_each(|unit| {
            if abort.load(Ordering::Relaxed) {
                return;
            }
            // Another worker on the same shard (a restarted pod beside its predecessor) may
            // have finished the unit since this run read the ledger: one small read per unit
            // saves redoing it.
            if let Ok(Some(rec)) = ledger::read_record(root, &name, &unit.spec.id) {
                let planned = by_unit.get(unit.spec.id.as_str());
                let newer = planned.is_none_or(|p| p.finished_unix_ms != rec.finished_unix_ms);
                if newer && rec.is_done_for(&unit.spec) {
                    done_elsewhere.fetch_add(1, Ordering::Relaxed);
                    bar.unit_done();
                    return;
                }
            }
            let ctx = UnitContext {
                on_error: opts.on_error,
                abort: &abort,
                progress: &bar,
            };
            let outcome = stage.run_unit(&unit.work, &ctx);
            if let Err(UnitFailure::Failed(_)) = &outcome {
                if opts.on_error == OnError::Fail {
                    abort.store(true, Ordering::Relaxed);
                }
            }
            let record = LedgerRecord::for_outcome(&name, &unit.spec, &outcome);
            if let Some(rec) = record {
                match ledger::commit_record(root, &rec) {
                    Ok(ledger::Committed::KeptOther) => {
                        done_elsewhere.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(_) => {}
                    Err(e) => write_errors.lock().expect("no poisoned lock").push(e),
                }
            }
            bar.unit_done();
            results
                .lock()
                .expect("no poisoned lock")
                .push((unit.spec.id.clone(), outcome));
        });
    });
    bar.finish();
    if let Some(e) = write_errors
        .into_inner()
        .expect("no poisoned lock")
        .into_iter()
        .next()
    {
        return Err(e.into());
    }
    let all = ledger::read_records(root, &name)?;
    ledger::rebuild_errors(root, &name, &all)?;

    let mut results = results.into_inner().expect("no poisoned lock");
    results.sort_by(|a, b| a.0.cmp(&b.0));
    let mut summary = RunSummary {
        stage: name.clone(),
        scope: plan.scope.clone(),
        shard: format!("{}/{}", opts.shard.index, opts.shard.count),
        units_total: units.len(),
        units_owned: owned.len(),
        units_skipped: owned.len() - pending.len(),
        units_run: 0,
        units_failed: 0,
        units_done_by_others: done_elsewhere.load(Ordering::Relaxed),
        rows_written: 0,
        quarantined: 0,
        ran: vec![],
        first_failure: None,
        seconds: 0.0,
    };
    for (id, r) in &results {
        match r {
            Ok(o) => {
                summary.units_run += 1;
                summary.rows_written += o.rows;
                summary.quarantined += o.quarantined.len();
                summary.ran.push(id.clone());
            }
            Err(UnitFailure::Failed(m)) => {
                summary.units_run += 1;
                summary.units_failed += 1;
                summary.ran.push(id.clone());
                summary.first_failure.get_or_insert_with(|| m.to_string());
            }
            Err(UnitFailure::Aborted) => {}
        }
    }
    summary.seconds = started.elapsed().as_secs_f64();
    marker.finished = Some(summary.clone());
    write_marker(root, &marker_rel, &marker)?;
    if let (OnError::Fail, Some(message)) = (opts.on_error, summary.first_failure.clone()) {
        return Err(JobError::UnitFailed {
            stage: name,
            message,
        });
    }
    Ok(summary)
}

/// Per-stage counts for `flowret status`.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct StageStatus {
    pub stage: String,
    /// Units in the stage's plans (every scope).
    pub units_planned: usize,
    pub done: usize,
    pub pending: usize,
    pub failed: usize,
    /// Rows written by done units.
    pub rows: u64,
    /// Records quarantined by done units.
    pub quarantined: usize,
    /// The workers of each scope's latest sharded run.
    pub workers: Vec<WorkerProgress>,
}

/// Where the workers of one scope's latest sharded run are, by shard index.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct WorkerProgress {
    pub scope: String,
    /// The shard count of the run (the latest started worker's).
    pub count: u32,
    /// Indices whose worker finished.
    pub finished: Vec<u32>,
    /// Indices whose worker started and has not finished: still running, or killed.
    pub running: Vec<u32>,
    /// Indices no worker has started.
    pub not_started: Vec<u32>,
}

/// The worker markers of `stage`, by scope, each scope's latest run (the count of the most
/// recently started worker) sorted into finished, running and unstarted indices.
fn worker_progress(root: &Root, stage: &str) -> Result<Vec<WorkerProgress>, JobError> {
    let dir = format!("{}/{stage}/_workers", layout::JOBS);
    let rels: Vec<String> = root
        .list(&dir)?
        .into_iter()
        .map(|o| o.rel)
        .filter(|r| r.ends_with(".json"))
        .collect();
    let prefix = format!("{dir}/");
    let mut by_scope: std::collections::BTreeMap<String, Vec<WorkerMarker>> = Default::default();
    for (rel, bytes) in rels.iter().zip(root.read_many(&rels)?) {
        let (Some(bytes), Some(scope)) = (
            bytes,
            rel.strip_prefix(&prefix)
                .and_then(|r| r.rsplit_once('/'))
                .map(|(scope, _)| scope.to_string()),
        ) else {
            continue;
        };
        // A marker is advisory: one that does not parse (another version's) is skipped.
        if let Ok(m) = serde_json::from_slice::<WorkerMarker>(&bytes) {
            by_scope.entry(scope).or_default().push(m);
        }
    }
    let mut out = Vec::new();
    for (scope, markers) in by_scope {
        let Some(latest) = markers.iter().max_by_key(|m| m.started_unix_ms) else {
            continue;
        };
        let count = latest.count;
        let mut p = WorkerProgress {
            scope,
            count,
            finished: vec![],
            running: vec![],
            not_started: vec![],
        };
        for index in 0..count {
            match markers
                .iter()
                .find(|m| m.count == count && m.index == index)
            {
                Some(m) if m.finished.is_some() => p.finished.push(index),
                Some(_) => p.running.push(index),
                None => p.not_started.push(index),
            }
        }
        out.push(p);
    }
    Ok(out)
}

/// Reads the ledger of every stage under the root: each stage's plans, its records (through
/// the ledger digest: a listing and the records written since the digest) and its worker
/// markers.
pub fn status(root: &Root) -> Result<Vec<StageStatus>, JobError> {
    let mut out = Vec::new();
    for stage in ledger::stages(root)? {
        let records = ledger::read_records(root, &stage)?;
        let plans = ledger::read_plans(root, &stage)?;
        let mut planned: Vec<&str> = plans
            .iter()
            .flat_map(|p| p.units.iter().map(String::as_str))
            .collect();
        planned.extend(records.iter().map(|r| r.unit.as_str()));
        planned.sort();
        planned.dedup();
        let done: Vec<&LedgerRecord> = records
            .iter()
            .filter(|r| r.status == UnitStatus::Done)
            .collect();
        let failed = records
            .iter()
            .filter(|r| r.status == UnitStatus::Failed)
            .count();
        out.push(StageStatus {
            stage: stage.clone(),
            units_planned: planned.len(),
            done: done.len(),
            pending: planned.len() - done.len() - failed,
            failed,
            rows: done.iter().map(|r| r.rows).sum(),
            quarantined: done.iter().map(|r| r.quarantined.len()).sum(),
            workers: worker_progress(root, &stage)?,
        });
    }
    Ok(out)
}
