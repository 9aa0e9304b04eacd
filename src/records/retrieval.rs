//! Retrieval runs' records: the methods and strategies a run names, and
//! `retrievals/<run>/summary.json` with its reader. Below the stages and the SQL catalog, so
//! the `retrievals` system table reads a run without knowing the stage that wrote it.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::model::vae::InputKind;
use crate::store::{layout, Root};

crate::choice_enum! {
    /// The retrieval methods.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum Method {
        /// FlowRetrieval: motion VAE embeddings.
        Flow = "flow",
        /// ProprioRetrieval: `(state_t, ee_pos_{t+k} - ee_pos_t)`.
        Proprio = "proprio",
        /// Behavior Retrieval: `concat(mu, action)` of an image-action VAE, min-max normalised
        /// score cut at `--threshold`.
        Br = "br",
    }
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

crate::choice_enum! {
    /// How prior frames are selected.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "kebab-case")]
    pub enum Strategy {
        /// The top `delta` of the prior by distance to the nearest target frame.
        TopDelta = "top-delta",
        /// The `k` nearest prior frames of every target frame.
        Knn = "knn",
    }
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

crate::choice_enum! {
    /// What a retrieval matches against the target demos.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum Unit {
        /// Single frames: each prior frame by its nearest target frame.
        Frame = "frame",
        /// Stretches of frames: the target demos cut into segments where their motion slows,
        /// each matched inside every prior episode by subsequence DTW
        /// (`pipelines/retrieve_flow_subtrajectory.sql`).
        Subtrajectory = "subtrajectory",
    }
    default Frame;
}

/// How much of the prior a top-delta run keeps: a fixed share, or `auto` (an [`AutoRule`]
/// chooses the cut from the data). `--delta 0.35`, `--delta auto`; in a pipeline file
/// `delta = 0.35` or `delta = "auto"`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Delta {
    /// The share in (0, 1]: the `ceil(delta * N)` nearest prior frames.
    Share(f64),
    /// The cut chosen by the run's [`AutoRule`].
    Auto,
}

impl Delta {
    /// The fixed share, `None` for `auto`.
    pub fn share(self) -> Option<f64> {
        match self {
            Delta::Share(d) => Some(d),
            Delta::Auto => None,
        }
    }
}

impl std::fmt::Display for Delta {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Delta::Share(d) => write!(f, "{d}"),
            Delta::Auto => f.write_str("auto"),
        }
    }
}

impl std::str::FromStr for Delta {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        if s.eq_ignore_ascii_case("auto") {
            return Ok(Delta::Auto);
        }
        s.parse::<f64>()
            .map(Delta::Share)
            .map_err(|_| format!("{s:?} is neither a share in (0, 1] nor \"auto\""))
    }
}

impl Serialize for Delta {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Delta::Share(d) => s.serialize_f64(*d),
            Delta::Auto => s.serialize_str("auto"),
        }
    }
}

impl<'de> Deserialize<'de> for Delta {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Share(f64),
            Word(String),
        }
        match Raw::deserialize(d)? {
            Raw::Share(x) => Ok(Delta::Share(x)),
            Raw::Word(w) => w.parse().map_err(serde::de::Error::custom),
        }
    }
}

crate::choice_enum! {
    /// The rules `--delta auto` chooses its cut by.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "kebab-case")]
    pub enum AutoRule {
        /// Importance-weighted retrieval's rule: keep the prior frames where the target's kernel
        /// density exceeds the prior's (`pipelines/retrieve_flow_density.sql`).
        DensityRatio = "density-ratio",
        /// Keep the prior frames as near the target as 90% of the target's own frames are to the
        /// other target demos (`pipelines/retrieve_flow_holdout.sql`).
        Holdout = "holdout",
    }
}

impl AutoRule {
    /// The label in summaries and run names.
    pub fn name(self) -> &'static str {
        match self {
            AutoRule::DensityRatio => "density-ratio",
            AutoRule::Holdout => "holdout",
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
    /// The share of the prior kept: the fixed `--delta`, or for `--delta auto` the one the
    /// rule chose (retrieved / N).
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
    /// How the cut was chosen, as the SQL reported it (its last statement's `cut_*` columns,
    /// the prefix dropped): for `--delta auto`, the rule and the values it chose by. Empty for
    /// a fixed cut.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub cut: BTreeMap<String, serde_json::Value>,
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

/// A `summary.json` that could not be read.
#[derive(Debug, thiserror::Error)]
pub enum SummaryError {
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    /// The file is there but is not a retrieval summary (another tool's, or damaged).
    #[error("{path}: not a retrieval summary: {source}")]
    Parse {
        path: String,
        source: serde_json::Error,
    },
}

/// The summary of run `run`, `None` when the run has none.
pub fn read_summary(root: &Root, run: &str) -> Result<Option<RetrievalSummary>, SummaryError> {
    parse_summary(root, &summary_path(run))
}

fn parse_summary(root: &Root, rel: &str) -> Result<Option<RetrievalSummary>, SummaryError> {
    let Some(bytes) = root.read(rel)? else {
        return Ok(None);
    };
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|source| SummaryError::Parse {
            path: format!("{}/{rel}", root.display()),
            source,
        })
}

/// Every run's summary under the root.
#[derive(Debug, Default)]
pub struct Summaries {
    /// The summaries that parse, by run name.
    pub runs: Vec<RetrievalSummary>,
    /// The `summary.json` files that do not, each with its error naming the file: set apart,
    /// so that one damaged file neither hides the other runs nor goes unreported.
    pub unreadable: Vec<SummaryError>,
}

/// Every run's summary under the root (a failing listing or read is an error; a file that is
/// not a summary is listed in [`Summaries::unreadable`]).
pub fn summaries(root: &Root) -> Result<Summaries, crate::store::StoreError> {
    let mut out = Summaries::default();
    for o in root.list(layout::RETRIEVALS)? {
        if !o.rel.ends_with("/summary.json") {
            continue;
        }
        match parse_summary(root, &o.rel) {
            Ok(Some(s)) => out.runs.push(s),
            Ok(None) => {}
            Err(SummaryError::Store(e)) => return Err(e),
            Err(e) => out.unreadable.push(e),
        }
    }
    out.runs.sort_by(|a, b| a.run.cmp(&b.run));
    Ok(out)
}
