//! Per-dataset mappings: which source fields fill flowret's canonical columns.
//!
//! A mapping only *reads* source fields; every field it does not consume whole is kept under
//! its own TFDS key, so nothing is dropped. Composite columns (DROID's state, a slice for
//! `ee_pos`) leave their source fields in place.

use std::ops::Range;

use super::tfds::{Dtype, Encoding, FeatureSpec, FeatureType, FeaturesSpec, Level};

/// A canonical vector column assembled from slices of source fields, concatenated in order.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct VectorSource {
    /// `(key, element range)` parts.
    pub parts: Vec<(String, Range<usize>)>,
}

impl VectorSource {
    fn whole(key: &str, n: usize) -> Self {
        VectorSource {
            parts: vec![(key.to_string(), 0..n)],
        }
    }

    /// Width of the assembled vector.
    pub fn width(&self) -> usize {
        self.parts.iter().map(|(_, r)| r.len()).sum()
    }

    /// The key this vector consumes whole, if it is exactly one whole field.
    fn consumed(&self, spec: &FeaturesSpec) -> Option<&str> {
        match self.parts.as_slice() {
            [(key, r)]
                if r.start == 0
                    && spec.get(key).and_then(FeatureSpec::entries_per_item) == Some(r.end) =>
            {
                Some(key)
            }
            _ => None,
        }
    }
}

/// Errors when a mapping does not fit a dataset's features.
#[derive(Debug, thiserror::Error)]
pub enum MappingError {
    /// A mapping needs a feature the dataset lacks or declares differently.
    #[error("mapping '{mapping}' needs {what} in features.json: {problem}")]
    Mismatch {
        mapping: String,
        what: String,
        problem: String,
    },
    /// The requested mapping name is unknown.
    #[error("unknown mapping '{0}' (known: droid, bridge, peg_world, generic)")]
    Unknown(String),
}

/// How one dataset's fields fill the canonical frame columns.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Mapping {
    /// `droid`, `bridge` or `generic`.
    pub name: String,
    /// Control frequency of the robot, when the dataset's documentation gives it.
    pub control_hz: Option<f32>,
    pub state: Option<VectorSource>,
    pub action: Option<VectorSource>,
    /// End-effector position (3), for ProprioRetrieval.
    pub ee_pos: Option<VectorSource>,
    pub language: Option<String>,
    pub reward: Option<String>,
    pub discount: Option<String>,
    pub is_first: Option<String>,
    pub is_last: Option<String>,
    pub is_terminal: Option<String>,
    /// Camera the flow stage uses unless told otherwise (column name).
    pub primary_camera: Option<String>,
}

/// DROID control frequency (`droid/robot_env.py: self.control_hz = 15`).
pub const DROID_CONTROL_HZ: f32 = 15.0;
/// Bridge-V2 control frequency (any4lerobot `oxe_utils/configs.py`: `control_frequency: 5`).
pub const BRIDGE_CONTROL_HZ: f32 = 5.0;

/// Names under which DROID releases appear in `dataset_info.json` (formats.md §1.4).
const DROID_NAMES: &[&str] = &["r2d2_faceblur", "droid_101", "droid", "droid_100"];
/// Nominal control rate of peg world (one simulator step per action).
pub const PEG_WORLD_CONTROL_HZ: f32 = 10.0;
/// Prefix of the peg-world datasets flowret's simulator writes.
const PEG_WORLD_PREFIX: &str = "peg_world";

/// Names of the rail Bridge-V2 RLDS copy (formats.md §3.1).
const BRIDGE_NAMES: &[&str] = &["bridge_dataset", "bridge_orig"];

fn float_width(spec: &FeaturesSpec, key: &str) -> Option<usize> {
    let f = spec.get(key)?;
    match &f.ty {
        FeatureType::Tensor {
            dtype,
            shape,
            encoding: Encoding::None,
        } if dtype.is_float() && shape.len() <= 1 && f.level == Level::Step => f.entries_per_item(),
        _ => None,
    }
}

fn has_step(spec: &FeaturesSpec, key: &str, want: fn(&FeatureType) -> bool) -> Option<String> {
    spec.get(key)
        .filter(|f| f.level == Level::Step && want(&f.ty))
        .map(|f| f.key.clone())
}

fn is_text(t: &FeatureType) -> bool {
    matches!(
        t,
        FeatureType::Text
            | FeatureType::Tensor {
                dtype: Dtype::String,
                ..
            }
    )
}
fn is_bool_scalar(t: &FeatureType) -> bool {
    matches!(t, FeatureType::Tensor { dtype: Dtype::Bool | Dtype::Int64 | Dtype::Int32, shape, .. } if shape.is_empty())
}
fn is_float_scalar(t: &FeatureType) -> bool {
    matches!(t, FeatureType::Tensor { dtype, shape, encoding: Encoding::None } if dtype.is_float() && shape.is_empty())
}

impl Mapping {
    /// The mapping named by `dataset_info.json:name` (DROID, Bridge), else the generic one.
    pub fn detect(source_name: &str) -> &'static str {
        if DROID_NAMES.contains(&source_name) {
            "droid"
        } else if BRIDGE_NAMES.contains(&source_name) {
            "bridge"
        } else if source_name.starts_with(PEG_WORLD_PREFIX) {
            "peg_world"
        } else {
            "generic"
        }
    }

    /// Builds mapping `name` against the dataset's features, checking it fits.
    pub fn build(name: &str, spec: &FeaturesSpec) -> Result<Mapping, MappingError> {
        let mismatch = |what: &str, problem: &str| MappingError::Mismatch {
            mapping: name.to_string(),
            what: what.to_string(),
            problem: problem.to_string(),
        };
        let need_vec = |key: &str, n: usize| -> Result<(), MappingError> {
            match float_width(spec, key) {
                Some(w) if w == n => Ok(()),
                Some(w) => Err(mismatch(
                    key,
                    &format!("expected a ({n},) float step tensor, found width {w}"),
                )),
                None => Err(mismatch(
                    key,
                    &format!("expected a ({n},) float step tensor, not present"),
                )),
            }
        };
        let mut m = Mapping {
            name: name.to_string(),
            control_hz: None,
            state: None,
            action: None,
            ee_pos: None,
            language: has_step(spec, "steps/language_instruction", is_text),
            reward: has_step(spec, "steps/reward", is_float_scalar),
            discount: has_step(spec, "steps/discount", is_float_scalar),
            is_first: has_step(spec, "steps/is_first", is_bool_scalar),
            is_last: has_step(spec, "steps/is_last", is_bool_scalar),
            is_terminal: has_step(spec, "steps/is_terminal", is_bool_scalar),
            primary_camera: None,
        };
        match name {
            "droid" => {
                // droid.py: action = concat(action_dict.cartesian_position, [gripper_position]);
                // the state is the observed counterpart, xyz + Euler rpy + gripper.
                let (cart, grip) = (
                    "steps/observation/cartesian_position",
                    "steps/observation/gripper_position",
                );
                need_vec(cart, 6)?;
                need_vec(grip, 1)?;
                need_vec("steps/action", 7)?;
                m.control_hz = Some(DROID_CONTROL_HZ);
                m.state = Some(VectorSource {
                    parts: vec![(cart.into(), 0..6), (grip.into(), 0..1)],
                });
                m.action = Some(VectorSource::whole("steps/action", 7));
                m.ee_pos = Some(VectorSource {
                    parts: vec![(cart.into(), 0..3)],
                });
                m.primary_camera = Some("exterior_image_1_left".into());
            }
            "bridge" => {
                // State is EEF [x, y, z, roll, pitch, yaw, gripper] (formats.md §3.1).
                need_vec("steps/observation/state", 7)?;
                need_vec("steps/action", 7)?;
                m.control_hz = Some(BRIDGE_CONTROL_HZ);
                m.state = Some(VectorSource::whole("steps/observation/state", 7));
                m.action = Some(VectorSource::whole("steps/action", 7));
                m.ee_pos = Some(VectorSource {
                    parts: vec![("steps/observation/state".into(), 0..3)],
                });
                m.primary_camera = Some("image_0".into());
            }
            "peg_world" => {
                // State: gripper x, y, z, closed, nut x, y, angle (sim::world::STATE_DIM).
                need_vec("steps/observation/state", 7)?;
                need_vec("steps/action", 7)?;
                m.control_hz = Some(PEG_WORLD_CONTROL_HZ);
                m.state = Some(VectorSource::whole("steps/observation/state", 7));
                m.action = Some(VectorSource::whole("steps/action", 7));
                m.ee_pos = Some(VectorSource {
                    parts: vec![("steps/observation/state".into(), 0..3)],
                });
                m.primary_camera = Some("image".into());
            }
            "generic" => {
                m.state = float_width(spec, "steps/observation/state")
                    .map(|n| VectorSource::whole("steps/observation/state", n));
                m.action = float_width(spec, "steps/action")
                    .map(|n| VectorSource::whole("steps/action", n));
                if m.language.is_none() {
                    m.language = has_step(
                        spec,
                        "steps/observation/natural_language_instruction",
                        is_text,
                    );
                }
            }
            other => return Err(MappingError::Unknown(other.to_string())),
        }
        Ok(m)
    }

    /// Source keys whose whole value lands in a canonical column (not repeated as a source
    /// column).
    pub fn consumed_keys(&self, spec: &FeaturesSpec) -> Vec<String> {
        let mut keys: Vec<String> = [&self.state, &self.action]
            .into_iter()
            .flatten()
            .filter_map(|v| v.consumed(spec).map(str::to_string))
            .collect();
        keys.extend(
            [
                &self.language,
                &self.reward,
                &self.discount,
                &self.is_first,
                &self.is_last,
                &self.is_terminal,
            ]
            .into_iter()
            .flatten()
            .cloned(),
        );
        keys
    }
}
