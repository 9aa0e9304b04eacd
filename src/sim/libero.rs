//! Peg world's target set as a LIBERO-layout HDF5 file (`<task>_demo.hdf5`, formats.md §4.1),
//! written with the pure-Rust `hdf5-writer`: `data` attributes (scalar strings) `problem_info` (JSON with
//! the language instruction), `env_args`, `macros_image_convention = "opengl"`, `num_demos`,
//! `total`; per demo `actions`, `states`, `rewards`, `dones`, and `obs/agentview_rgb` stored
//! **upside down** as robosuite's opengl convention renders them, `obs/ee_pos`, `obs/ee_ori`,
//! `obs/ee_states`, `obs/gripper_states`. Fields LIBERO has and peg world cannot fill honestly
//! (joint states, robot states, MJCF model) are left out rather than faked.

use std::path::{Path, PathBuf};

use hdf5_writer::{AttributeBuilder, DatasetBuilder, Hdf5Builder, WriteOptions};

use super::world::STATE_DIM;

/// One demo to write: its rendered frames, per-step states and actions, and whether it ended
/// in success (LIBERO's `rewards` and `dones`).
pub struct Demo<'a> {
    pub frames: &'a [Vec<u8>],
    pub states: &'a [[f32; STATE_DIM]],
    pub actions: &'a [[f32; 7]],
    pub success: bool,
}

/// Errors writing the file, naming it where the file system failed.
#[derive(Debug, thiserror::Error)]
pub enum LiberoError {
    #[error("HDF5 writer: {0}")]
    Writer(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Half the finger gap of an open / closed gripper (table units), as `gripper_states`.
const FINGER_OPEN: f64 = 0.05;
const FINGER_CLOSED: f64 = 0.02;

fn err(e: impl std::fmt::Display) -> LiberoError {
    LiberoError::Writer(e.to_string())
}

/// Writes `episodes` (all of one task) to `path` in LIBERO's layout.
pub fn write(
    path: &Path,
    episodes: &[Demo<'_>],
    size: u32,
    instruction: &str,
) -> Result<(), LiberoError> {
    let mut b = Hdf5Builder::new();
    let problem = serde_json::json!({"problem_name": "peg_world", "domain_name": "flowret", "language_instruction": instruction});
    let env_args =
        serde_json::json!({"type": 1, "env_name": "PegWorld", "env_kwargs": {"camera_size": size}});
    // Scalar text attributes: hdf5-writer writes variable-length strings only as arrays, which
    // LIBERO's readers (`json.loads(attrs["problem_info"])`) cannot take; a scalar fixed-length
    // string reads back as bytes, which they can.
    let text = |name: &str, value: &str| AttributeBuilder::fixed_string(name, value);
    b = b
        .group_attribute("data", text("env_name", "peg_world"))
        .group_attribute("data", text("problem_info", &problem.to_string()))
        .group_attribute("data", text("env_args", &env_args.to_string()))
        .group_attribute("data", text("macros_image_convention", "opengl"))
        .group_attribute(
            "data",
            AttributeBuilder::scalar("num_demos", episodes.len() as i64).map_err(err)?,
        )
        .group_attribute(
            "data",
            AttributeBuilder::scalar(
                "total",
                episodes.iter().map(|e| e.frames.len() as i64).sum::<i64>(),
            )
            .map_err(err)?,
        );
    for (i, ep) in episodes.iter().enumerate() {
        let t = ep.frames.len() as u64;
        let g = format!("data/demo_{i}");
        let states: Vec<f64> = ep.states.iter().flatten().map(|x| *x as f64).collect();
        b = b
            .group_attribute(
                &g,
                AttributeBuilder::scalar("num_samples", t as i64).map_err(err)?,
            )
            .group_attribute(
                &g,
                AttributeBuilder::vector("init_state", &states[..STATE_DIM]).map_err(err)?,
            );
        let actions: Vec<f64> = ep.actions.iter().flatten().map(|x| *x as f64).collect();
        let last = |i: u64| (i + 1 == t) as u8;
        let ee_pos: Vec<f64> = ep
            .states
            .iter()
            .flat_map(|s| [s[0] as f64, s[1] as f64, s[2] as f64])
            .collect();
        let ee_ori = vec![0.0f64; 3 * t as usize];
        let ee_states: Vec<f64> = ep
            .states
            .iter()
            .flat_map(|s| [s[0] as f64, s[1] as f64, s[2] as f64, 0.0, 0.0, 0.0])
            .collect();
        let gripper: Vec<f64> = ep
            .states
            .iter()
            .flat_map(|s| {
                let g = if s[3] > 0.5 {
                    FINGER_CLOSED
                } else {
                    FINGER_OPEN
                };
                [g, -g]
            })
            .collect();
        // robosuite's opengl convention: rows bottom to top.
        let row = (size * 3) as usize;
        let pixels: Vec<u8> = ep
            .frames
            .iter()
            .flat_map(|f| f.chunks_exact(row).rev().flatten().copied())
            .collect();
        let d = |name: &str| format!("{g}/{name}");
        b = b
            .dataset(DatasetBuilder::typed_data(d("actions"), [t, 7], &actions).map_err(err)?)
            .dataset(
                DatasetBuilder::typed_data(d("states"), [t, STATE_DIM as u64], &states)
                    .map_err(err)?,
            )
            .dataset(
                DatasetBuilder::typed_data(
                    d("rewards"),
                    [t],
                    &(0..t)
                        .map(|i| last(i) * ep.success as u8)
                        .collect::<Vec<u8>>(),
                )
                .map_err(err)?,
            )
            .dataset(
                DatasetBuilder::typed_data(d("dones"), [t], &(0..t).map(last).collect::<Vec<u8>>())
                    .map_err(err)?,
            )
            .dataset(
                DatasetBuilder::typed_data(
                    d("obs/agentview_rgb"),
                    [t, size as u64, size as u64, 3],
                    &pixels,
                )
                .map_err(err)?,
            )
            .dataset(DatasetBuilder::typed_data(d("obs/ee_pos"), [t, 3], &ee_pos).map_err(err)?)
            .dataset(DatasetBuilder::typed_data(d("obs/ee_ori"), [t, 3], &ee_ori).map_err(err)?)
            .dataset(
                DatasetBuilder::typed_data(d("obs/ee_states"), [t, 6], &ee_states).map_err(err)?,
            )
            .dataset(
                DatasetBuilder::typed_data(d("obs/gripper_states"), [t, 2], &gripper)
                    .map_err(err)?,
            );
    }
    let bytes = b
        .into_plan()
        .map_err(err)?
        .encode(WriteOptions::default())
        .map_err(err)?;
    std::fs::write(path, bytes).map_err(|source| LiberoError::Io {
        path: path.to_path_buf(),
        source,
    })
}
