//! A trained policy on disk, `policies/<name>/`: its weights (`policy.safetensors`, the
//! network's config in their metadata) and its training summary (`policy.json`), with their
//! readers. `flowret train-policy` writes both; the evaluation, the report and the CLI read
//! them here.
//!
//! The summary records the training request (`options`) as its writer declares it; a reader
//! that has no use for it reads it as [`serde::de::IgnoredAny`], so this record does not depend
//! on the training stage's types.

use serde::{Deserialize, Serialize};

use crate::model::adam::AdamConfig;
use crate::model::policy::{Policy, PolicyConfig};
use crate::model::store::{self as models, ModelStoreError};
use crate::store::{layout, Root};

/// Key of the weights' metadata holding the network's config.
pub const META_POLICY: &str = "flowret.policy_config";

/// The training summary stored as `policies/<name>/policy.json`; `O` is the training request.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PolicyInfo<O> {
    /// The policy's name, its folder under `policies/`.
    pub policy: String,
    /// The training run's identity (its options and the prepared samples, hashed).
    pub run_id: String,
    /// The retrieval run whose manifest it trained on.
    pub manifest: String,
    /// The retrieval method of the manifest (`flow`, `proprio`, `br`).
    pub method: String,
    /// The prepared samples' identity.
    pub samples_id: String,
    /// The network.
    pub config: PolicyConfig,
    /// The training request.
    pub options: O,
    /// The optimiser's settings.
    pub adam: AdamConfig,
    /// Trainable parameters.
    pub parameters: usize,
    /// Forward-pass floating-point operations per sample.
    pub forward_flops_per_sample: u64,
    /// Samples of each role the run read.
    pub target_samples: usize,
    pub retrieved_samples: usize,
    /// Means of the last tenth of the training log.
    pub final_bc_mse: f64,
    pub final_flow_mse: f64,
}

/// `policies/<name>/policy.json`, relative to the root.
pub fn info_rel(name: &str) -> String {
    format!("{}/{name}/policy.json", layout::POLICIES)
}

/// `policies/<name>/policy.safetensors`, relative to the root.
pub fn weights_rel(name: &str) -> String {
    format!("{}/{name}/policy.safetensors", layout::POLICIES)
}

fn shown(root: &Root, rel: &str) -> String {
    format!("{}/{rel}", root.display().trim_end_matches('/'))
}

/// The training summary of policy `name`, if the policy exists (no weights read).
pub fn read_info<O: for<'de> Deserialize<'de>>(
    root: &Root,
    name: &str,
) -> Result<Option<PolicyInfo<O>>, ModelStoreError> {
    let rel = info_rel(name);
    let Some(bytes) = root.read(&rel)? else {
        return Ok(None);
    };
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|e| ModelStoreError::Bad {
            path: shown(root, &rel),
            problem: e.to_string(),
        })
}

/// Loads policy `name`: the weights with their config, and the training summary.
pub fn load_policy<O: for<'de> Deserialize<'de>>(
    root: &Root,
    name: &str,
) -> Result<(Policy, PolicyInfo<O>), ModelStoreError> {
    let weights = weights_rel(name);
    let bad = |p: String| ModelStoreError::Bad {
        path: shown(root, &weights),
        problem: p,
    };
    let bytes = root.read(&weights)?.ok_or_else(|| {
        bad(format!(
            "no trained policy {name:?} (run `flowret train-policy --name {name}`)"
        ))
    })?;
    let (tensors, meta) = models::from_safetensors(&bytes, &shown(root, &weights))?;
    let config: PolicyConfig = meta
        .get(META_POLICY)
        .and_then(|s| serde_json::from_str(s).ok())
        .ok_or_else(|| bad(format!("no {META_POLICY} metadata")))?;
    let policy = Policy::from_tensors(config, &tensors).map_err(|e| bad(e.to_string()))?;
    let info = read_info(root, name)?.ok_or_else(|| ModelStoreError::Bad {
        path: shown(root, &info_rel(name)),
        problem: "missing".into(),
    })?;
    Ok((policy, info))
}
