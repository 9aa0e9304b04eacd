//! Where each table and ledger lives under a dataset root. Paths are Hive-partitioned
//! (`frames/dataset=<name>/part-<unit>.parquet`) so DuckDB, pyarrow, polars and DataFusion open
//! them as tables with no flowret code.

/// Folder of the frames table.
pub const FRAMES: &str = "frames";
/// Folder of the episodes table.
pub const EPISODES: &str = "episodes";
/// Folder of the flows table.
pub const FLOWS: &str = "flows";
/// Folder of the embeddings table (`embeddings/model=<id>/dataset=<name>/part-<unit>.parquet`).
pub const EMBEDDINGS: &str = "embeddings";
/// Folder of the VAE loss logs (`vae_loss/model=<id>/loss.parquet`).
pub const VAE_LOSS: &str = "vae_loss";
/// Folder of the retrieval runs (`retrievals/<run>/manifest.parquet` and `summary.json`).
pub const RETRIEVALS: &str = "retrievals";
/// Table name of the retrieval manifests (the files under [`RETRIEVALS`]).
pub const MANIFEST: &str = "manifest";
/// Folder of the trained policies (`policies/<name>/`: weights, summary, loss curve,
/// evaluations).
pub const POLICIES: &str = "policies";
/// Folder of the policy loss logs (`policy_loss/policy=<name>/loss.parquet`).
pub const POLICY_LOSS: &str = "policy_loss";
/// Folder of the retrieval reports (`reports/<run>/index.html` and its figures).
pub const REPORTS: &str = "reports";
/// Folder of the job ledgers.
pub const JOBS: &str = "_jobs";
/// Staged files start with this, so every Parquet reader skips them (hidden files).
pub const STAGING_PREFIX: &str = ".";
/// Separates a staged file's final name from the writing process id.
pub const STAGING_INFIX: &str = ".staging-";
/// Separates a staged file's process id and counter from the writing host's name.
pub const STAGING_HOST_SEPARATOR: char = '@';

/// The name of a file staged for `final_name` by process `pid` of host `host`, the `n`-th this
/// process staged: `.<final_name>.staging-<pid>-<n>@<host>`.
pub fn staging_name(final_name: &str, pid: u32, n: u64, host: &str) -> String {
    format!("{STAGING_PREFIX}{final_name}{STAGING_INFIX}{pid}-{n}{STAGING_HOST_SEPARATOR}{host}")
}

/// Who wrote a staged file, from its name: the process id and, when the name has one, the
/// host (names written without a host are read as this host's). `None` for other files.
pub fn staging_owner(file_name: &str) -> Option<(u32, Option<&str>)> {
    let rest = file_name.strip_prefix(STAGING_PREFIX)?;
    let (_, tail) = rest.rsplit_once(STAGING_INFIX)?;
    let (process, host) = match tail.split_once(STAGING_HOST_SEPARATOR) {
        Some((process, host)) => (process, Some(host)),
        None => (tail, None),
    };
    let pid = process.split('-').next()?.parse().ok()?;
    Some((pid, host))
}

/// True for the files of a table folder: Parquet, neither staged (`.`) nor private (`_`) —
/// what readers (DataFusion, DuckDB, pyarrow) read, so what a stage that reads the table must
/// fingerprint.
pub fn is_table_file(file_name: &str) -> bool {
    file_name.ends_with(".parquet") && !file_name.starts_with(['.', '_'])
}

/// The longest name a dataset, retrieval run or policy may take, in bytes. A name becomes one
/// path segment (`dataset=<name>`, `retrievals/<name>/`) and sits inside staged file names with
/// a prefix and a suffix; 255 bytes is the longest file name ext4, XFS, APFS and NTFS allow, so
/// 128 leaves room for the rest of the segment.
pub const MAX_NAME_BYTES: usize = 128;

/// Why `name` cannot name a dataset, a retrieval run or a policy, `None` when it can: one to
/// [`MAX_NAME_BYTES`] letters, digits, `_`, `-` and `.`, not starting with `.` or `_` (which
/// readers treat as hidden). So a name never leaves its folder (`/`, `..`), never needs quoting
/// in a path or a Hive partition (`=`, `%`), and reaches SQL only as a bound literal.
pub fn name_problem(name: &str) -> Option<String> {
    if name.is_empty() {
        return Some("is empty".into());
    }
    if name.len() > MAX_NAME_BYTES {
        return Some(format!(
            "is {} bytes long; at most {MAX_NAME_BYTES}",
            name.len()
        ));
    }
    if name.starts_with(['.', '_']) {
        return Some("starts with '.' or '_', which readers hide".into());
    }
    name.chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.')))
        .map(|c| format!("holds {c:?}: letters, digits, '_', '-' and '.' only"))
}

/// True for names a dataset (partition value), a retrieval run or a policy may take: those
/// [`name_problem`] finds nothing wrong with.
pub fn valid_dataset_name(name: &str) -> bool {
    name_problem(name).is_none()
}

/// `<table>/dataset=<name>/part-<unit>.parquet`.
pub fn table_part(table: &str, dataset: &str, unit: &str) -> String {
    format!("{table}/dataset={dataset}/part-{unit}.parquet")
}

/// The `(dataset, unit)` of `<table>/dataset=<name>/part-<unit>.parquet`; `None` for any other
/// path (staged files, other tables).
pub fn parse_table_part<'a>(table: &str, rel: &'a str) -> Option<(&'a str, &'a str)> {
    let rest = rel.strip_prefix(table)?.strip_prefix("/dataset=")?;
    let (dataset, file) = rest.split_once('/')?;
    let unit = file.strip_prefix("part-")?.strip_suffix(".parquet")?;
    (!unit.contains('/')).then_some((dataset, unit))
}

/// `embeddings/model=<id>/dataset=<name>/part-<unit>.parquet`.
pub fn embedding_part(model_id: &str, dataset: &str, unit: &str) -> String {
    format!("{EMBEDDINGS}/model={model_id}/dataset={dataset}/part-{unit}.parquet")
}

/// `vae_loss/model=<id>/loss.parquet`.
pub fn vae_loss_part(model_id: &str) -> String {
    format!("{VAE_LOSS}/model={model_id}/loss.parquet")
}

/// `policy_loss/policy=<name>/loss.parquet`.
pub fn policy_loss_part(policy: &str) -> String {
    format!("{POLICY_LOSS}/policy={policy}/loss.parquet")
}

/// The ledger record of one unit: `_jobs/<stage>/<unit>.json`.
pub fn ledger_record(stage: &str, unit: &str) -> String {
    format!("{JOBS}/{stage}/{unit}.json")
}

/// A stage's plan for one scope (all units a run of that scope listed).
pub fn ledger_plan(stage: &str, scope: &str) -> String {
    format!("{JOBS}/{stage}/_plans/{scope}.json")
}

/// What worker `index` of `count` last did in one scope of a stage (see `job::WorkerMarker`).
/// The file name starts with `_` too, so readers that skip the ledger's own files by name
/// never take a marker for a unit record.
pub fn ledger_worker(stage: &str, scope: &str, index: u32, count: u32) -> String {
    format!("{JOBS}/{stage}/_workers/{scope}/_shard-{index}-of-{count}.json")
}

/// A stage's quarantine log.
pub fn ledger_errors(stage: &str) -> String {
    format!("{JOBS}/{stage}/errors.jsonl")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn staging_names_round_trip() {
        let name = staging_name("part-a.parquet", 4242, 7, "node-3.cluster");
        assert_eq!(name, ".part-a.parquet.staging-4242-7@node-3.cluster");
        assert_eq!(staging_owner(&name), Some((4242, Some("node-3.cluster"))));
        // A name staged without a host is this host's.
        assert_eq!(
            staging_owner(".part-a.parquet.staging-4242-7"),
            Some((4242, None))
        );
        assert_eq!(staging_owner("part-a.parquet"), None);
        assert_eq!(staging_owner(".part-a.parquet.staging-x-7@h"), None);
        assert!(valid_dataset_name("bridge_dataset-1.0"));
        assert!(
            !valid_dataset_name("a/b") && !valid_dataset_name("_x") && !valid_dataset_name("a=b")
        );
    }

    #[test]
    fn names_that_would_escape_or_need_quoting_are_refused_with_a_reason() {
        for bad in [
            "..", "../x", "a/../b", "a;b", "a'b", "a\"b", "a\0b", "a b", "a%2e", "\u{e9}",
        ] {
            assert!(name_problem(bad).is_some(), "{bad:?}");
        }
        let long = "a".repeat(MAX_NAME_BYTES + 1);
        assert_eq!(
            name_problem(&long).as_deref(),
            Some("is 129 bytes long; at most 128")
        );
        assert!(valid_dataset_name(&long[1..]));
        assert_eq!(
            name_problem("a;b").as_deref(),
            Some("holds ';': letters, digits, '_', '-' and '.' only")
        );
    }
}
