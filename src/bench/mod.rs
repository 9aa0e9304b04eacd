//! Benchmarks, each run beside a peer in the same run and reported as a ratio.

pub mod flow;
pub mod flow_storage;
pub mod ingest;
pub mod knn;
pub mod pipeline;
pub mod retrieve;
pub mod scenes;
pub mod vae;

/// The JSON object a peer script printed last on its standard output, once it has succeeded
/// (the peers print one object per run on its own line, after whatever their frameworks log).
fn peer_json(
    script: &std::path::Path,
    out: &std::process::Output,
) -> Result<serde_json::Value, BenchError> {
    if !out.status.success() {
        return Err(BenchError::Failed(format!(
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        )));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or("");
    serde_json::from_str(line).map_err(|e| {
        BenchError::Failed(format!(
            "{}: output is not JSON: {e}: {text}",
            script.display()
        ))
    })
}

/// Bytes of every file under a local folder (none for a missing one).
fn dir_bytes(dir: &std::path::Path) -> u64 {
    crate::store::local_files(dir)
        .iter()
        .filter_map(|p| std::fs::metadata(p).ok())
        .map(|m| m.len())
        .sum()
}

/// Maps an I/O error to a [`BenchError`] saying what was being done.
fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> BenchError {
    let what = what.into();
    move |source| BenchError::Io { what, source }
}

/// A benchmark failure with its message.
fn failed(e: impl std::fmt::Display) -> BenchError {
    BenchError::Failed(e.to_string())
}

/// Errors of a benchmark.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Synth(#[from] crate::sources::synth::SynthError),
    #[error("{what}: {source}")]
    Io {
        what: String,
        source: std::io::Error,
    },
    #[error("{0}")]
    Failed(String),
}
