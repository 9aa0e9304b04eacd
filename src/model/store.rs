//! Trained models in a dataset root: `models/<model-id>/model.safetensors` (weights, with the
//! config in the file's metadata) beside `model.json` (config and training summary), and the
//! pointers `models/latest.json` and `models/latest-image-action.json` naming the model the
//! last finished training of each input kind produced (flow and image-action models serve
//! different retrieval methods, so one never replaces the other as the default).
//!
//! The model id is the first 16 hex digits of SHA-256 over the config JSON and every
//! parameter's name, shape and little-endian bytes: the same weights and config give the same
//! id on any machine, and any change gives another.

use std::collections::HashMap;

use bytes::Bytes;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::vae::{InputKind, Vae, VaeConfig};
use super::ModelError;
use crate::store::{Root, StoreError};

/// Folder of the models.
pub const MODELS: &str = "models";
/// Key of the weights file's metadata holding the config.
pub const META_CONFIG: &str = "flowret.vae_config";

/// `models/<id>/model.safetensors`.
pub fn weights_path(id: &str) -> String {
    format!("{MODELS}/{id}/model.safetensors")
}

/// `models/<id>/model.json`.
pub fn info_path(id: &str) -> String {
    format!("{MODELS}/{id}/model.json")
}

fn latest_path(kind: InputKind) -> String {
    match kind {
        InputKind::Flow => format!("{MODELS}/latest.json"),
        other => format!("{MODELS}/latest-{}.json", other.name()),
    }
}

/// Errors of the model store.
#[derive(Debug, thiserror::Error)]
pub enum ModelStoreError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("{path}: {problem}")]
    Bad { path: String, problem: String },
    #[error("{root}: no model {id:?}; models here: {available:?}")]
    Unknown {
        root: String,
        id: String,
        available: Vec<String>,
    },
    #[error("{root}: no trained model (run `flowret train-vae` first)")]
    NoModel { root: String },
    #[error("{root}: no trained {kind} model (run `flowret train-vae --input {kind}` first)")]
    NoModelOfKind { root: String, kind: &'static str },
    #[error("{root}: model {id} reads {found} inputs; this needs a {wanted} model")]
    WrongKind {
        root: String,
        id: String,
        found: &'static str,
        wanted: &'static str,
    },
}

/// The id of a model's weights and config.
pub fn model_id(vae: &Vae) -> Result<String, ModelError> {
    let mut h = Sha256::new();
    h.update(serde_json::to_string(&vae.config).map_err(|e| ModelError::Config(e.to_string()))?);
    for (name, t) in vae.tensors() {
        h.update(name.as_bytes());
        h.update(format!("{:?}", t.dims()).as_bytes());
        for v in t.flatten_all()?.to_vec1::<f32>()? {
            h.update(v.to_le_bytes());
        }
    }
    Ok(hex::encode(&h.finalize()[..8]))
}

/// Serialises named tensors with string metadata as safetensors bytes.
pub fn to_safetensors(
    tensors: &[(String, Tensor)],
    meta: HashMap<String, String>,
) -> Result<Bytes, ModelError> {
    let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), Some(meta))
        .map_err(|e| ModelError::Config(format!("cannot serialise tensors: {e}")))?;
    Ok(Bytes::from(bytes))
}

/// Named tensors and string metadata of a safetensors file.
pub type SafetensorsContent = (HashMap<String, Tensor>, HashMap<String, String>);

/// The tensors and metadata of safetensors bytes; errors name `path`.
pub fn from_safetensors(bytes: &[u8], path: &str) -> Result<SafetensorsContent, ModelStoreError> {
    let bad = |problem: String| ModelStoreError::Bad {
        path: path.to_string(),
        problem,
    };
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
        .map_err(|e| bad(format!("cannot load tensors: {e}")))?;
    Ok((tensors, meta.metadata().clone().unwrap_or_default()))
}

/// Writes a model's weights (config in the metadata) and returns its id.
pub fn write_weights(root: &Root, vae: &Vae) -> Result<String, ModelStoreError> {
    let id = model_id(vae)?;
    let config =
        serde_json::to_string(&vae.config).map_err(|e| ModelError::Config(e.to_string()))?;
    let bytes = to_safetensors(
        &vae.tensors(),
        HashMap::from([(META_CONFIG.to_string(), config)]),
    )?;
    root.write(&weights_path(&id), bytes)?;
    Ok(id)
}

/// Records `id` as the latest trained model of its input kind.
pub fn set_latest(root: &Root, id: &str, kind: InputKind) -> Result<(), ModelStoreError> {
    let body = serde_json::json!({ "model_id": id }).to_string();
    root.write(&latest_path(kind), Bytes::from(body))?;
    Ok(())
}

/// Ids of the models under `models/` (those with weights).
pub fn list_models(root: &Root) -> Result<Vec<String>, ModelStoreError> {
    let mut ids: Vec<String> = root
        .list(MODELS)?
        .into_iter()
        .filter_map(|o| {
            let rest = o.rel.strip_prefix(MODELS)?.strip_prefix('/')?;
            let id = rest.strip_suffix("/model.safetensors")?;
            (!id.contains('/') && !id.starts_with(['_', '.'])).then(|| id.to_string())
        })
        .collect();
    ids.sort();
    Ok(ids)
}

/// The model `id`, checked to be of `kind` when one is given, or the latest trained model of
/// `kind` (flow when `None`).
pub fn resolve(
    root: &Root,
    id: Option<&str>,
    kind: Option<InputKind>,
) -> Result<String, ModelStoreError> {
    let available = list_models(root)?;
    let (id, wanted) = match id {
        Some(id) => (id.to_string(), kind),
        None => {
            let kind = kind.unwrap_or_default();
            let path = latest_path(kind);
            let Some(bytes) = root.read(&path)? else {
                let mut of_kind = Vec::new();
                for a in &available {
                    if config_of(root, a)?.input.kind() == kind {
                        of_kind.push(a.clone());
                    }
                }
                return match of_kind.as_slice() {
                    [only] => Ok(only.clone()),
                    _ if available.is_empty() => Err(ModelStoreError::NoModel {
                        root: root.display().to_string(),
                    }),
                    _ => Err(ModelStoreError::NoModelOfKind {
                        root: root.display().to_string(),
                        kind: kind.name(),
                    }),
                };
            };
            let v: serde_json::Value =
                serde_json::from_slice(&bytes).map_err(|e| ModelStoreError::Bad {
                    path: path.clone(),
                    problem: e.to_string(),
                })?;
            let id = v["model_id"].as_str().ok_or_else(|| ModelStoreError::Bad {
                path: path.clone(),
                problem: "no model_id".into(),
            })?;
            (id.to_string(), Some(kind))
        }
    };
    if !available.contains(&id) {
        return Err(ModelStoreError::Unknown {
            root: root.display().to_string(),
            id,
            available,
        });
    }
    if let Some(wanted) = wanted {
        let found = config_of(root, &id)?.input.kind();
        if found != wanted {
            return Err(ModelStoreError::WrongKind {
                root: root.display().to_string(),
                id,
                found: found.name(),
                wanted: wanted.name(),
            });
        }
    }
    Ok(id)
}

/// The config of model `id`: from its `model.json` (no weights read), else from the weights'
/// metadata (models written without a training summary).
pub fn config_of(root: &Root, id: &str) -> Result<VaeConfig, ModelStoreError> {
    #[derive(Deserialize)]
    struct Info {
        config: VaeConfig,
    }
    match read_info::<Info>(root, id)? {
        Some(i) => Ok(i.config),
        None => Ok(load(root, id)?.config),
    }
}

/// Loads model `id`, checking that its weights still hash to its id.
pub fn load(root: &Root, id: &str) -> Result<Vae, ModelStoreError> {
    let path = weights_path(id);
    let display = format!("{}/{path}", root.display().trim_end_matches('/'));
    let bytes = root.read(&path)?.ok_or_else(|| ModelStoreError::Unknown {
        root: root.display().to_string(),
        id: id.to_string(),
        available: list_models(root).unwrap_or_default(),
    })?;
    let (tensors, meta) = from_safetensors(&bytes, &display)?;
    let config: VaeConfig = meta
        .get(META_CONFIG)
        .ok_or_else(|| ModelStoreError::Bad {
            path: display.clone(),
            problem: format!("no {META_CONFIG} metadata"),
        })
        .and_then(|c| {
            serde_json::from_str(c).map_err(|e| ModelStoreError::Bad {
                path: display.clone(),
                problem: format!("bad {META_CONFIG} metadata: {e}"),
            })
        })?;
    let vae = Vae::from_tensors(config, &tensors).map_err(|e| ModelStoreError::Bad {
        path: display.clone(),
        problem: e.to_string(),
    })?;
    let actual = model_id(&vae)?;
    if actual != id {
        return Err(ModelStoreError::Bad {
            path: display,
            problem: format!("weights hash to {actual}, not to the model id {id} (file changed?)"),
        });
    }
    Ok(vae)
}

/// Writes `models/<id>/model.json`.
pub fn write_info<T: Serialize>(root: &Root, id: &str, info: &T) -> Result<(), ModelStoreError> {
    let body = serde_json::to_vec_pretty(info).map_err(|e| ModelError::Config(e.to_string()))?;
    root.write(&info_path(id), Bytes::from(body))?;
    Ok(())
}

/// Reads `models/<id>/model.json`.
pub fn read_info<T: for<'de> Deserialize<'de>>(
    root: &Root,
    id: &str,
) -> Result<Option<T>, ModelStoreError> {
    let path = info_path(id);
    match root.read(&path)? {
        None => Ok(None),
        Some(b) => serde_json::from_slice(&b)
            .map(Some)
            .map_err(|e| ModelStoreError::Bad {
                path,
                problem: e.to_string(),
            }),
    }
}
