//! Exports of a retrieval run into the formats other trainers read: `flowret export`.
//!
//! A peer of the stages (it reads what they wrote: the manifest through
//! [`crate::records::manifest`], frames and flows through [`crate::input`]) that writes outside
//! the root, into a folder of its own that appears whole or not at all.
//!
//! - [`lerobot`]: a LeRobot v3.0 dataset (`meta/`, `data/`), loadable by `LeRobotDataset`.
//! - [`stats`]: the per-feature statistics LeRobot keeps in `meta/stats.json`, in one pass.

pub mod lerobot;
pub mod stats;

crate::choice_enum! {
    /// The formats `flowret export` writes.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Format {
        /// A LeRobot v3.0 dataset (`meta/`, `data/`), pictures embedded, for `LeRobotDataset`.
        Lerobot = "lerobot",
    }
    default Lerobot;
}

/// Errors exporting; each names the file (and the row or episode) at fault.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Manifest(#[from] crate::records::manifest::ManifestError),
    #[error(transparent)]
    Input(#[from] crate::input::VaeDataError),
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Parquet {
        path: String,
        source: parquet::errors::ParquetError,
    },
    #[error("{0}: already exists; export into a new folder (or remove it first)")]
    Exists(String),
    /// Input the export cannot turn into the format; the message names the file and row.
    #[error("{0}")]
    Bad(String),
}
