//! Benchmarks, each run beside a peer in the same run and reported as a ratio.

pub mod flow;
pub mod flow_storage;
pub mod ingest;
pub mod knn;
pub mod pipeline;
pub mod retrieve;
pub mod scenes;
pub mod vae;

use std::path::PathBuf;

/// A peer script shipped with flowret: the text of `scripts/peers/<name>` compiled into the
/// binary, so `flowret bench` runs its peers from any directory, a fresh clone's or none.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerScript {
    /// FAISS's exact search (`bench knn`, `bench retrieve`), which also draws their random data.
    FaissKnn,
    /// OpenCV's DIS on ground-truth pairs (`bench flow`).
    DisFlowEval,
    /// flowret's `small` VAE in JAX/Flax (`bench vae`).
    FlaxVae,
    /// The DIS + PCA retrieval baseline (`bench scenes`).
    FlowPcaBaseline,
}

impl PeerScript {
    /// The script's file name under `scripts/peers/`.
    pub fn file_name(self) -> &'static str {
        match self {
            PeerScript::FaissKnn => "faiss_knn.py",
            PeerScript::DisFlowEval => "dis_flow_eval.py",
            PeerScript::FlaxVae => "flax_vae.py",
            PeerScript::FlowPcaBaseline => "flow_pca_baseline.py",
        }
    }

    /// The script's text as compiled in.
    pub fn text(self) -> &'static str {
        match self {
            PeerScript::FaissKnn => include_str!("../../scripts/peers/faiss_knn.py"),
            PeerScript::DisFlowEval => include_str!("../../scripts/peers/dis_flow_eval.py"),
            PeerScript::FlaxVae => include_str!("../../scripts/peers/flax_vae.py"),
            PeerScript::FlowPcaBaseline => {
                include_str!("../../scripts/peers/flow_pca_baseline.py")
            }
        }
    }

    /// A file holding the compiled-in text, to hand to Python: written once under the
    /// temporary directory, in a folder named by the text's hash (a copy from another flowret
    /// build is never run), through a temporary name and a rename (two benches starting at once
    /// never run a half-written file).
    pub fn path(self) -> Result<PathBuf, BenchError> {
        use sha2::{Digest, Sha256};
        let text = self.text();
        let hash = hex::encode(&Sha256::digest(text.as_bytes())[..8]);
        let dir = std::env::temp_dir().join(format!("flowret-peers-{hash}"));
        let path = dir.join(self.file_name());
        if std::fs::read(&path).is_ok_and(|bytes| bytes == text.as_bytes()) {
            return Ok(path);
        }
        std::fs::create_dir_all(&dir).map_err(io(dir.display().to_string()))?;
        let staged = dir.join(format!(".{}.{}", self.file_name(), std::process::id()));
        std::fs::write(&staged, text).map_err(io(staged.display().to_string()))?;
        std::fs::rename(&staged, &path).map_err(io(path.display().to_string()))?;
        Ok(path)
    }
}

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
