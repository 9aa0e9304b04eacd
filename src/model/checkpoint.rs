//! Training checkpoints as safetensors: a model's parameters (`param.<name>`), Adam's moments
//! (`adam.m.<name>`, `adam.v.<name>`), the loss log so far (`log.<column>`) and a JSON state
//! (the run id, Adam's step and config, the model config) in the metadata. Shared by the VAE
//! and the policy trainings, so both resume the same way.

use std::collections::HashMap;

use candle_core::{Device, Tensor};

use super::adam::{Adam, AdamConfig, Moments};
use super::store::{from_safetensors, to_safetensors, ModelStoreError};
use super::ModelError;
use crate::store::Root;

/// What a checkpoint holds besides its log columns.
pub struct Checkpoint {
    /// Every tensor by name (parameters, moments, log columns).
    pub tensors: HashMap<String, Tensor>,
    /// The JSON state written with it.
    pub state: serde_json::Value,
    /// The file as the user sees it, for messages.
    pub display: String,
}

/// Writes `params` (named, in the optimiser's order), `adam`, the log columns and `state`
/// (which gains `adam_step` and `adam`) to `rel`.
pub fn save(
    root: &Root,
    rel: &str,
    meta_key: &str,
    params: Vec<(String, Tensor)>,
    adam: &Adam,
    log: Vec<(String, Tensor)>,
    mut state: serde_json::Value,
) -> Result<(), ModelError> {
    let dev = &Device::Cpu;
    let mut tensors = Vec::new();
    for ((name, t), mo) in params.into_iter().zip(&adam.moments) {
        let dims = t.dims().to_vec();
        tensors.push((
            format!("adam.m.{name}"),
            Tensor::from_slice(&mo.m, dims.as_slice(), dev)?,
        ));
        tensors.push((
            format!("adam.v.{name}"),
            Tensor::from_slice(&mo.v, dims.as_slice(), dev)?,
        ));
        tensors.push((format!("param.{name}"), t));
    }
    tensors.extend(log.into_iter().map(|(k, t)| (format!("log.{k}"), t)));
    state["adam_step"] = adam.step.into();
    state["adam"] =
        serde_json::to_value(&adam.config).map_err(|e| ModelError::Config(e.to_string()))?;
    let bytes = to_safetensors(
        &tensors,
        HashMap::from([(meta_key.to_string(), state.to_string())]),
    )?;
    root.write(rel, bytes)
        .map_err(|e| ModelError::Config(e.to_string()))
}

/// A log column as a tensor.
pub fn column<T: candle_core::WithDType>(values: Vec<T>) -> Result<Tensor, ModelError> {
    let n = values.len();
    Ok(Tensor::from_vec(values, n, &Device::Cpu)?)
}

/// Reads the checkpoint at `rel`, if there is one.
pub fn load(root: &Root, rel: &str, meta_key: &str) -> Result<Option<Checkpoint>, ModelStoreError> {
    let Some(bytes) = root.read(rel)? else {
        return Ok(None);
    };
    let display = format!("{}/{rel}", root.display().trim_end_matches('/'));
    let (tensors, meta) = from_safetensors(&bytes, &display)?;
    let state = meta
        .get(meta_key)
        .and_then(|s| serde_json::from_str(s).ok())
        .ok_or_else(|| ModelStoreError::Bad {
            path: display.clone(),
            problem: format!("no {meta_key} metadata"),
        })?;
    Ok(Some(Checkpoint {
        tensors,
        state,
        display,
    }))
}

impl Checkpoint {
    /// An error naming the checkpoint.
    pub fn bad(&self, problem: String) -> ModelStoreError {
        ModelStoreError::Bad {
            path: self.display.clone(),
            problem,
        }
    }

    /// A field of the state.
    pub fn state_field<T: serde::de::DeserializeOwned>(
        &self,
        key: &str,
    ) -> Result<T, ModelStoreError> {
        serde_json::from_value(self.state[key].clone()).map_err(|e| self.bad(format!("{key}: {e}")))
    }

    /// The model's parameters by name.
    pub fn params(&self) -> HashMap<String, Tensor> {
        self.tensors
            .iter()
            .filter_map(|(k, t)| Some((k.strip_prefix("param.")?.to_string(), t.clone())))
            .collect()
    }

    /// The values of tensor `name`.
    pub fn values<T: candle_core::WithDType>(&self, name: &str) -> Result<Vec<T>, ModelStoreError> {
        self.tensors
            .get(name)
            .ok_or_else(|| self.bad(format!("no tensor {name}")))?
            .flatten_all()
            .and_then(|t| t.to_vec1::<T>())
            .map_err(|e| self.bad(format!("{name}: {e}")))
    }

    /// A log column.
    pub fn log<T: candle_core::WithDType>(&self, column: &str) -> Result<Vec<T>, ModelStoreError> {
        self.values(&format!("log.{column}"))
    }

    /// The optimiser for parameters `names` (in the model's order), with its step.
    pub fn adam<'a>(
        &self,
        names: impl Iterator<Item = &'a String>,
    ) -> Result<Adam, ModelStoreError> {
        let config: AdamConfig = self.state_field("adam")?;
        let step: u64 = self.state_field("adam_step")?;
        let mut moments = Vec::new();
        for name in names {
            moments.push(Moments {
                m: self.values(&format!("adam.m.{name}"))?,
                v: self.values(&format!("adam.v.{name}"))?,
            });
        }
        Ok(Adam {
            config,
            moments,
            step,
        })
    }
}
