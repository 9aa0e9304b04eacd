//! Benchmarks, each run beside a peer in the same run and reported as a ratio.

pub mod flow;
pub mod ingest;
pub mod knn;
pub mod retrieve;
pub mod vae;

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
