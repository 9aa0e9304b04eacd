//! The job ledger: one JSON record per unit under `_jobs/<stage>/`, written after the unit's
//! outputs are committed, so a record always describes outputs that exist.

use serde::{Deserialize, Serialize};

use crate::store::{layout, Root, StoreError};

/// What identifies a unit's input: a changed fingerprint means the unit must be redone.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputFingerprint {
    /// Path or URL of the input.
    pub path: String,
    /// Size in bytes.
    pub size: u64,
    /// Modification time in nanoseconds since the epoch (or an object store's ETag).
    pub version: String,
}

/// One record or range the unit could not use, kept out of the output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Quarantined {
    /// The source file.
    pub file: String,
    /// Byte offset of the record in the file.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub offset: Option<u64>,
    /// Index of the record (episode) in the file.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub record: Option<u64>,
    /// The feature key concerned.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    /// What is wrong.
    pub reason: String,
}

impl std::fmt::Display for Quarantined {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.file)?;
        if let Some(r) = self.record {
            write!(f, ": record {r}")?;
        }
        if let Some(o) = self.offset {
            write!(f, " at offset {o}")?;
        }
        write!(f, ": {}", self.reason)
    }
}

/// An output file a unit committed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct OutputFile {
    /// Path relative to the root.
    pub path: String,
    pub rows: u64,
    pub bytes: u64,
}

/// Final state of a unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum UnitStatus {
    /// Outputs committed (possibly with quarantined records).
    Done,
    /// Nothing committed; the error says why. Re-runs retry it.
    Failed,
}

/// The ledger record of one unit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LedgerRecord {
    pub stage: String,
    pub unit: String,
    pub status: UnitStatus,
    pub inputs: Vec<InputFingerprint>,
    /// Hash of everything besides the inputs that shapes the output.
    pub config_hash: String,
    pub outputs: Vec<OutputFile>,
    /// Rows of the unit's main output.
    pub rows: u64,
    pub quarantined: Vec<Quarantined>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// flowret version that wrote the record.
    pub flowret_version: String,
    /// When the unit finished (ledger metadata, never part of a data row).
    pub finished_unix_ms: u64,
}

/// Errors reading the ledger.
#[derive(Debug, thiserror::Error)]
pub enum LedgerError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("{path}: malformed ledger record: {source}")]
    Malformed {
        path: String,
        source: serde_json::Error,
    },
}

/// The ledger digest of `stage`: every record as of its writing, with the version and size
/// its object was listed with, so a reader lists the records and GETs only those written
/// since (a stage of 10^4 units is one listing and one read, not 10^4 reads).
pub fn ledger_digest(stage: &str) -> String {
    format!("{}/{stage}/_digest.json", layout::JOBS)
}

/// Record reads past which a reader rewrites the digest: below it, refreshing the digest
/// would cost more than the reads it saves the next reader.
pub const DIGEST_REWRITE_MISSES: usize = 64;
/// ... and the share of the stage's records those reads must be (one in this many), so the
/// workers of a wide run, each finishing with a few new records, rewrite a large digest a few
/// times over the run rather than once each.
pub const DIGEST_REWRITE_FRACTION: usize = 8;

/// One record as the digest keeps it.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct DigestEntry {
    rel: String,
    size: u64,
    version: String,
    record: LedgerRecord,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Digest {
    records: Vec<DigestEntry>,
}

/// True for the path of a unit record under `_jobs/<stage>/` (not a plan, digest, worker
/// marker or the error log: every name of the ledger's own starts with `_`, or is
/// `errors.jsonl`).
fn is_record_path(dir: &str, rel: &str) -> bool {
    let Some(inner) = rel.strip_prefix(dir).and_then(|r| r.strip_prefix('/')) else {
        return false;
    };
    inner.ends_with(".json") && !inner.split('/').any(|part| part.starts_with('_'))
}

/// Reads every unit record of `stage`, sorted by unit.
pub fn read_records(root: &Root, stage: &str) -> Result<Vec<LedgerRecord>, LedgerError> {
    Ok(read_records_counted(root, stage)?.0)
}

/// [`read_records`], and how many record objects it had to GET (those the digest did not
/// hold at their listed version). The digest is a cache: a missing or unreadable one only
/// means more reads, and it is rewritten once a reader needed [`DIGEST_REWRITE_MISSES`]
/// reads and an eighth of the records ([`DIGEST_REWRITE_FRACTION`]).
pub fn read_records_counted(
    root: &Root,
    stage: &str,
) -> Result<(Vec<LedgerRecord>, usize), LedgerError> {
    let dir = format!("{}/{stage}", layout::JOBS);
    let listed: Vec<_> = root
        .list(&dir)?
        .into_iter()
        .filter(|o| is_record_path(&dir, &o.rel))
        .collect();
    let digest_rel = ledger_digest(stage);
    let mut cached: std::collections::HashMap<String, DigestEntry> = root
        .read(&digest_rel)?
        .and_then(|b| serde_json::from_slice::<Digest>(&b).ok())
        .map(|d| d.records.into_iter().map(|e| (e.rel.clone(), e)).collect())
        .unwrap_or_default();
    let misses: Vec<String> = listed
        .iter()
        .filter(|o| {
            cached
                .get(&o.rel)
                .is_none_or(|e| e.version != o.version || e.size != o.size)
        })
        .map(|o| o.rel.clone())
        .collect();
    let mut fresh = std::collections::HashMap::new();
    for (rel, bytes) in misses.iter().zip(root.read_many(&misses)?) {
        // Deleted between the listing and the read (a gc, another worker's rewrite).
        let Some(bytes) = bytes else {
            continue;
        };
        let rec: LedgerRecord =
            serde_json::from_slice(&bytes).map_err(|source| LedgerError::Malformed {
                path: rel.clone(),
                source,
            })?;
        fresh.insert(rel.clone(), rec);
    }
    let mut entries = Vec::with_capacity(listed.len());
    for o in listed {
        let record = match fresh.remove(&o.rel) {
            Some(r) => r,
            None => match cached.remove(&o.rel) {
                Some(e) => e.record,
                None => continue,
            },
        };
        entries.push(DigestEntry {
            rel: o.rel,
            size: o.size,
            version: o.version,
            record,
        });
    }
    let mut out: Vec<LedgerRecord> = entries.iter().map(|e| e.record.clone()).collect();
    out.sort_by(|a, b| a.unit.cmp(&b.unit));
    if misses.len() >= DIGEST_REWRITE_MISSES.max(entries.len() / DIGEST_REWRITE_FRACTION) {
        let json = serde_json::to_vec(&Digest { records: entries }).expect("digests serialize");
        root.write(&digest_rel, json.into())?;
    }
    Ok((out, misses.len()))
}

/// Writes a unit's record atomically, replacing any record already there.
pub fn write_record(root: &Root, rec: &LedgerRecord) -> Result<(), StoreError> {
    let json = serde_json::to_vec_pretty(rec).expect("ledger records serialize");
    root.write(&layout::ledger_record(&rec.stage, &rec.unit), json.into())
}

/// Reads one unit's record, `None` when it has none.
pub fn read_record(
    root: &Root,
    stage: &str,
    unit: &str,
) -> Result<Option<LedgerRecord>, LedgerError> {
    let rel = layout::ledger_record(stage, unit);
    let Some(bytes) = root.read(&rel)? else {
        return Ok(None);
    };
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|source| LedgerError::Malformed { path: rel, source })
}

/// How [`commit_record`] left a unit's record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Committed {
    /// There was no record: this one is it.
    Created,
    /// Another worker had already recorded the same unit done, for the same inputs and
    /// configuration (the same outputs, which are deterministic): its record stays.
    KeptOther,
    /// The record there was of other inputs or configuration, or a failure: replaced.
    Replaced,
}

/// True when `rec` records the unit done for the same inputs and configuration as `other`.
pub fn same_work_done(rec: &LedgerRecord, other: &LedgerRecord) -> bool {
    rec.status == UnitStatus::Done
        && rec.inputs == other.inputs
        && rec.config_hash == other.config_hash
}

/// Commits a unit's record once its outputs are committed. The first worker to record a unit
/// wins (a conditional put), so two workers that ran the same unit at once (a restarted pod
/// beside its still-running predecessor) leave one record; a stale record (other inputs or
/// configuration, or a failure) is replaced.
pub fn commit_record(root: &Root, rec: &LedgerRecord) -> Result<Committed, LedgerError> {
    let json = serde_json::to_vec_pretty(rec).expect("ledger records serialize");
    let rel = layout::ledger_record(&rec.stage, &rec.unit);
    if root.write_new(&rel, json.clone().into())? {
        return Ok(Committed::Created);
    }
    match read_record(root, &rec.stage, &rec.unit)? {
        Some(existing) if same_work_done(&existing, rec) => Ok(Committed::KeptOther),
        _ => {
            root.write(&rel, json.into())?;
            Ok(Committed::Replaced)
        }
    }
}

/// The plan of one scope: every unit a run listed, so `status` can count pending units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub stage: String,
    pub scope: String,
    pub units: Vec<String>,
}

/// Reads every plan of `stage`.
pub fn read_plans(root: &Root, stage: &str) -> Result<Vec<Plan>, LedgerError> {
    let dir = format!("{}/{stage}/_plans", layout::JOBS);
    let mut out = Vec::new();
    for obj in root.list(&dir)? {
        let Some(bytes) = root.read(&obj.rel)? else {
            continue;
        };
        out.push(
            serde_json::from_slice(&bytes).map_err(|source| LedgerError::Malformed {
                path: obj.rel.clone(),
                source,
            })?,
        );
    }
    Ok(out)
}

/// Stages that have a ledger under the root.
pub fn stages(root: &Root) -> Result<Vec<String>, StoreError> {
    let mut names: Vec<String> = root
        .list(layout::JOBS)?
        .into_iter()
        .filter_map(|o| {
            o.rel
                .strip_prefix(&format!("{}/", layout::JOBS))
                .and_then(|r| r.split('/').next())
                .map(str::to_string)
        })
        .collect();
    names.sort();
    names.dedup();
    Ok(names)
}

/// Rewrites `_jobs/<stage>/errors.jsonl` from the records: every quarantined record and every
/// failed unit, one JSON object a line, sorted by unit then offset. Rebuilt rather than
/// appended so concurrent workers and re-runs never duplicate or interleave lines.
pub fn rebuild_errors(
    root: &Root,
    stage: &str,
    records: &[LedgerRecord],
) -> Result<usize, StoreError> {
    let mut lines = Vec::new();
    for rec in records {
        for q in &rec.quarantined {
            let mut v = serde_json::to_value(q).expect("serializable");
            v["unit"] = rec.unit.clone().into();
            v["stage"] = stage.into();
            lines.push(v);
        }
        if let (UnitStatus::Failed, Some(e)) = (rec.status, &rec.error) {
            lines.push(serde_json::json!({"stage": stage, "unit": rec.unit, "file": rec.inputs.first().map(|i| i.path.clone()), "reason": e, "unit_failed": true}));
        }
    }
    let mut text = String::new();
    for l in &lines {
        text.push_str(&l.to_string());
        text.push('\n');
    }
    let path = layout::ledger_errors(stage);
    if lines.is_empty() {
        root.delete(&path)?;
    } else {
        root.write(&path, text.into())?;
    }
    Ok(lines.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(config_hash: &str, status: UnitStatus, rows: u64) -> LedgerRecord {
        LedgerRecord {
            stage: "flow".into(),
            unit: "ds/part-0".into(),
            status,
            inputs: vec![],
            config_hash: config_hash.into(),
            outputs: vec![],
            rows,
            quarantined: vec![],
            error: None,
            flowret_version: "test".into(),
            finished_unix_ms: rows,
        }
    }

    #[test]
    fn the_digest_serves_unchanged_records_and_never_a_stale_one() {
        let tmp = tempfile::tempdir().unwrap();
        let root = Root::open(tmp.path().to_str().unwrap()).unwrap();
        let n = DIGEST_REWRITE_MISSES + 6;
        let unit = |i: usize| {
            let mut r = record("a", UnitStatus::Done, i as u64);
            r.unit = format!("ds/part-{i:03}");
            r
        };
        for i in 0..n {
            write_record(&root, &unit(i)).unwrap();
        }
        let all: Vec<LedgerRecord> = (0..n).map(unit).collect();
        // The first reader GETs every record and leaves the digest.
        assert_eq!(
            read_records_counted(&root, "flow").unwrap(),
            (all.clone(), n)
        );
        assert!(root.read(&ledger_digest("flow")).unwrap().is_some());
        // The next one GETs none.
        assert_eq!(
            read_records_counted(&root, "flow").unwrap(),
            (all.clone(), 0)
        );
        // A rewritten record is read again, a deleted one is gone, a new one is read.
        // (Local versions are modification times: wait out their resolution.)
        std::thread::sleep(std::time::Duration::from_millis(20));
        let mut changed = unit(3);
        changed.rows = 1000;
        changed.config_hash = "b".into();
        write_record(&root, &changed).unwrap();
        root.delete(&layout::ledger_record("flow", &unit(5).unit))
            .unwrap();
        let mut extra = unit(n);
        extra.unit = "ds/part-999".into();
        write_record(&root, &extra).unwrap();
        let mut want = all;
        want[3] = changed;
        want.remove(5);
        want.push(extra);
        assert_eq!(
            read_records_counted(&root, "flow").unwrap(),
            (want.clone(), 2)
        );
        // A digest that does not parse is only a cache miss.
        root.write(&ledger_digest("flow"), "{".into()).unwrap();
        assert_eq!(read_records(&root, "flow").unwrap(), want);
    }

    #[test]
    fn the_first_record_of_the_same_work_wins_and_a_stale_one_is_replaced() {
        let tmp = tempfile::tempdir().unwrap();
        let root = Root::open(tmp.path().to_str().unwrap()).unwrap();
        let first = record("a", UnitStatus::Done, 1);
        assert_eq!(commit_record(&root, &first).unwrap(), Committed::Created);
        // A twin that ran the same unit: its record does not replace the first.
        let twin = record("a", UnitStatus::Done, 2);
        assert_eq!(commit_record(&root, &twin).unwrap(), Committed::KeptOther);
        assert_eq!(
            read_record(&root, "flow", "ds/part-0").unwrap(),
            Some(first)
        );
        // A failure never replaces the same work done.
        let failed = record("a", UnitStatus::Failed, 3);
        assert_eq!(commit_record(&root, &failed).unwrap(), Committed::KeptOther);
        // Another configuration's record is stale: replaced.
        let other = record("b", UnitStatus::Done, 4);
        assert_eq!(commit_record(&root, &other).unwrap(), Committed::Replaced);
        assert_eq!(
            read_record(&root, "flow", "ds/part-0").unwrap(),
            Some(other)
        );
        // No staged file is left beside the record.
        let names: Vec<_> = crate::store::local_files(tmp.path())
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["part-0.json"]);
    }
}
