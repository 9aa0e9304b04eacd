//! A writer of synthetic RLDS datasets in TFDS's on-disk layout (`dataset_info.json`,
//! `features.json`, `<name>-<split>.tfrecord-XXXXX-of-YYYYY` shards) with DROID's feature
//! spec, for the ingest benchmark and the resume tests, which need many large shards.
//!
//! Episodes are deterministic in the seed. Camera frames are real JPEGs (encoded once per
//! distinct picture and reused), so every byte ingest reads is what a TFDS writer would have
//! produced for such pictures.

use std::path::{Path, PathBuf};

use bytes::Bytes;
use serde_json::{json, Value};

use super::example::ExampleBuilder;
use super::tfds::{features_dict, VersionDirWriter, WriteError};

/// Errors writing a synthetic dataset.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot encode a synthetic frame: {0}")]
    Image(String),
}

/// What to generate.
#[derive(Debug, Clone)]
pub struct SynthOptions {
    /// Dataset name (shard prefix and `dataset_info.json:name`).
    pub name: String,
    /// Shard files of the `train` split.
    pub shards: usize,
    pub episodes_per_shard: usize,
    pub steps_per_episode: usize,
    /// Camera frame height and width (DROID's are 180x320).
    pub height: u32,
    pub width: u32,
    pub seed: u64,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            name: "synthetic_droid".into(),
            shards: 4,
            episodes_per_shard: 4,
            steps_per_episode: 20,
            height: 180,
            width: 320,
            seed: 0,
        }
    }
}

/// DROID's three cameras.
const CAMERAS: [&str; 3] = [
    "exterior_image_1_left",
    "exterior_image_2_left",
    "wrist_image_left",
];
/// Distinct pictures per camera, cycled through: enough that consecutive steps differ.
const DISTINCT_FRAMES: usize = 16;
/// JPEG quality of TF's `encode_jpeg` default as TFDS uses it (formats.md §1.3).
const JPEG_QUALITY: u8 = 95;

/// A small deterministic generator (SplitMix64); no statistical demands here.
struct Rng(u64);
impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
}

fn tensor(shape: &[usize], dtype: &str) -> Value {
    json!({
        "pythonClassName": "tensorflow_datasets.core.features.tensor_feature.Tensor",
        "tensor": {"shape": {"dimensions": shape.iter().map(|d| d.to_string()).collect::<Vec<_>>()}, "dtype": dtype, "encoding": "none"}
    })
}

fn scalar(dtype: &str) -> Value {
    json!({
        "pythonClassName": "tensorflow_datasets.core.features.scalar.Scalar",
        "tensor": {"shape": {}, "dtype": dtype, "encoding": "none"}
    })
}

fn text() -> Value {
    json!({"pythonClassName": "tensorflow_datasets.core.features.text_feature.Text", "text": {}})
}

/// DROID 1.0.0's `features.json` tree (formats.md §2.1) at the given image size.
pub fn droid_features_json(height: u32, width: u32) -> Value {
    let image = json!({
        "pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
        "image": {"shape": {"dimensions": [height.to_string(), width.to_string(), "3"]}, "dtype": "uint8", "encodingFormat": "jpeg"}
    });
    let mut obs = serde_json::Map::new();
    for c in CAMERAS {
        obs.insert(c.into(), image.clone());
    }
    obs.insert("cartesian_position".into(), tensor(&[6], "float64"));
    obs.insert("gripper_position".into(), tensor(&[1], "float64"));
    obs.insert("joint_position".into(), tensor(&[7], "float64"));
    let steps = features_dict(json!({
        "observation": features_dict(Value::Object(obs)),
        "action_dict": features_dict(json!({
            "cartesian_position": tensor(&[6], "float64"),
            "cartesian_velocity": tensor(&[6], "float64"),
            "gripper_position": tensor(&[1], "float64"),
            "gripper_velocity": tensor(&[1], "float64"),
            "joint_position": tensor(&[7], "float64"),
            "joint_velocity": tensor(&[7], "float64"),
        })),
        "action": tensor(&[7], "float64"),
        "discount": scalar("float32"),
        "reward": scalar("float32"),
        "is_first": scalar("bool"),
        "is_last": scalar("bool"),
        "is_terminal": scalar("bool"),
        "language_instruction": text(),
        "language_instruction_2": text(),
        "language_instruction_3": text(),
    }));
    features_dict(json!({
        "steps": {
            "pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
            "sequence": {"feature": steps, "length": "-1"}
        },
        "episode_metadata": features_dict(json!({"file_path": text(), "recording_folderpath": text()})),
    }))
}

fn encode_frame(h: u32, w: u32, camera: usize, k: usize) -> Result<Bytes, SynthError> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        let (cx, cy) = ((k * 13 + camera * 40) as u32 % w, (k * 7) as u32 % h);
        let inside = x.abs_diff(cx) < w / 10 && y.abs_diff(cy) < h / 6;
        if inside {
            image::Rgb([230, 40, (k * 15) as u8])
        } else {
            image::Rgb([
                (x * 255 / w) as u8,
                (y * 255 / h) as u8,
                (camera * 80 + (x ^ y) as usize % 17) as u8,
            ])
        }
    });
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY)
        .encode_image(&img)
        .map_err(|e| SynthError::Image(e.to_string()))?;
    Ok(Bytes::from(out))
}

fn floats(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.unit() * 2.0 - 1.0).collect()
}

/// One DROID-shaped episode as a serialized Example.
fn episode(rng: &mut Rng, frames: &[Vec<Bytes>], steps: usize, index: usize) -> Vec<u8> {
    let mut b = ExampleBuilder::new();
    for (c, cam) in CAMERAS.iter().enumerate() {
        let imgs = (0..steps)
            .map(|t| frames[c][(index + t) % frames[c].len()].clone())
            .collect();
        b.bytes(&format!("steps/observation/{cam}"), imgs);
    }
    let cart = floats(rng, 6 * steps);
    let grip = floats(rng, steps);
    let acart = floats(rng, 6 * steps);
    let agrip = floats(rng, steps);
    let action: Vec<f32> = (0..steps)
        .flat_map(|t| acart[t * 6..t * 6 + 6].iter().copied().chain([agrip[t]]))
        .collect();
    b.floats("steps/observation/cartesian_position", cart)
        .floats("steps/observation/gripper_position", grip)
        .floats("steps/observation/joint_position", floats(rng, 7 * steps))
        .floats("steps/action_dict/cartesian_position", acart)
        .floats(
            "steps/action_dict/cartesian_velocity",
            floats(rng, 6 * steps),
        )
        .floats("steps/action_dict/gripper_position", agrip)
        .floats("steps/action_dict/gripper_velocity", floats(rng, steps))
        .floats("steps/action_dict/joint_position", floats(rng, 7 * steps))
        .floats("steps/action_dict/joint_velocity", floats(rng, 7 * steps))
        .floats("steps/action", action)
        .floats("steps/discount", vec![1.0; steps])
        .floats(
            "steps/reward",
            (0..steps).map(|t| (t + 1 == steps) as u8 as f32).collect(),
        )
        .ints(
            "steps/is_first",
            (0..steps).map(|t| (t == 0) as i64).collect(),
        )
        .ints(
            "steps/is_last",
            (0..steps).map(|t| (t + 1 == steps) as i64).collect(),
        )
        .ints(
            "steps/is_terminal",
            (0..steps).map(|t| (t + 1 == steps) as i64).collect(),
        );
    let lang = Bytes::from(format!("synthetic task {}", index % 7));
    b.bytes("steps/language_instruction", vec![lang; steps])
        .bytes("steps/language_instruction_2", vec![Bytes::new(); steps])
        .bytes("steps/language_instruction_3", vec![Bytes::new(); steps]);
    let path = format!("/synthetic/success/ep{index:06}/trajectory.h5");
    b.bytes(
        "episode_metadata/file_path",
        vec![Bytes::from(path.clone())],
    )
    .bytes(
        "episode_metadata/recording_folderpath",
        vec![Bytes::from(path.replace("trajectory.h5", "recordings/MP4"))],
    );
    b.encode()
}

/// Writes the dataset into `dir` (created); returns the shard paths.
pub fn write_rlds(dir: &Path, o: &SynthOptions) -> Result<Vec<PathBuf>, SynthError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| SynthError::Io {
            path: path.clone(),
            source,
        }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let frames: Vec<Vec<Bytes>> = (0..CAMERAS.len())
        .map(|c| {
            (0..DISTINCT_FRAMES)
                .map(|k| encode_frame(o.height, o.width, c, k))
                .collect::<Result<_, _>>()
        })
        .collect::<Result<_, _>>()?;
    let mut rng = Rng(o.seed);
    let mut out = VersionDirWriter::create(dir, &o.name, o.shards)?;
    let mut paths = Vec::new();
    for s in 0..o.shards {
        let records = (0..o.episodes_per_shard).map(|e| {
            episode(
                &mut rng,
                &frames,
                o.steps_per_episode,
                s * o.episodes_per_shard + e,
            )
        });
        paths.push(out.write_shard(records)?);
    }
    out.finish(
        &droid_features_json(o.height, o.width),
        "flowret.synth",
        "flowret synthetic dataset with DROID's feature spec",
    )?;
    Ok(paths)
}
