//! Retrieval runs' records: the methods and strategies a run names, and
//! `retrievals/<run>/summary.json` with its reader. Below the stages and the SQL catalog, so
//! the `retrievals` system table reads a run without knowing the stage that wrote it.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::model::vae::InputKind;
use crate::store::{layout, Root};

/// The retrieval methods.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// FlowRetrieval: motion VAE embeddings.
    Flow,
    /// ProprioRetrieval: `(state_t, ee_pos_{t+k} - ee_pos_t)`.
    Proprio,
    /// Behavior Retrieval: `concat(mu, action)` of an image-action VAE, min-max normalised
    /// score cut at `--threshold`.
    Br,
}

impl Method {
    /// The label written into the manifest.
    pub fn name(self) -> &'static str {
        match self {
            Method::Flow => "flow",
            Method::Proprio => "proprio",
            Method::Br => "br",
        }
    }

    /// The kind of model whose embeddings the method compares (`None`: no model).
    pub fn input_kind(self) -> Option<InputKind> {
        match self {
            Method::Flow => Some(InputKind::Flow),
            Method::Proprio => None,
            Method::Br => Some(InputKind::ImageAction),
        }
    }
}

/// How prior frames are selected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Strategy {
    /// The top `delta` of the prior by distance to the nearest target frame.
    TopDelta,
    /// The `k` nearest prior frames of every target frame.
    Knn,
}

impl Strategy {
    /// The label used in run names and summaries.
    pub fn name(self) -> &'static str {
        match self {
            Strategy::TopDelta => "top-delta",
            Strategy::Knn => "knn",
        }
    }
}

/// `retrievals/<run>/summary.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RetrievalSummary {
    pub run: String,
    pub method: Method,
    pub strategy: Strategy,
    pub target: String,
    pub priors: Vec<String>,
    pub delta: f64,
    pub k: usize,
    /// Behavior Retrieval's cut on the normalised score (br runs only).
    #[serde(default)]
    pub threshold: Option<f64>,
    pub min_flow: f32,
    pub model_id: Option<String>,
    /// Candidate prior frames (after the small-motion filter): the N of ceil(delta * N).
    pub n_prior: Option<u64>,
    /// Target frames used (after the filter).
    pub n_target: u64,
    pub retrieved: u64,
    /// The threshold: the largest retrieved distance.
    pub eta: Option<f32>,
    /// Retrieved rows per prior dataset.
    pub retrieved_per_dataset: BTreeMap<String, u64>,
    /// The SQL as run, parameters bound.
    pub sql: String,
    pub sql_source: String,
    /// Seconds from opening the session to the manifest's last row encoded (the query and
    /// the encoding overlap).
    pub query_seconds: f64,
    /// Seconds to finish the manifest and the summary's other fields.
    pub write_seconds: f64,
    /// Each SQL statement's seconds, in order (the last one's include encoding its rows), for
    /// whoever tunes the SQL; empty in summaries written before flowret recorded them.
    #[serde(default)]
    pub statement_seconds: Vec<f64>,
}

/// Where a run's manifest lives.
pub fn manifest_path(run: &str) -> String {
    format!("{}/{run}/manifest.parquet", layout::RETRIEVALS)
}

/// Where a run's summary lives.
pub fn summary_path(run: &str) -> String {
    format!("{}/{run}/summary.json", layout::RETRIEVALS)
}

/// Every run's summary under the root, by run name.
pub fn summaries(root: &Root) -> Result<Vec<RetrievalSummary>, crate::store::StoreError> {
    let mut out = Vec::new();
    for o in root.list(layout::RETRIEVALS)? {
        if o.rel.ends_with("/summary.json") {
            if let Some(bytes) = root.read(&o.rel)? {
                match serde_json::from_slice::<RetrievalSummary>(&bytes) {
                    Ok(s) => out.push(s),
                    Err(e) => eprintln!(
                        "warning: {}/{}: not a retrieval summary: {e}",
                        root.display(),
                        o.rel
                    ),
                }
            }
        }
    }
    out.sort_by(|a, b| a.run.cmp(&b.run));
    Ok(out)
}
