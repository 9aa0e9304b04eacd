//! The paper's Square Assembly composition in peg world, written as RLDS (TFRecord shards with
//! `features.json` and `dataset_info.json`, as TFDS writes them):
//! - **target**: demos in background A placing the nut on the square peg;
//! - **prior, useful**: demos in background B placing on the square peg (same motion, other look);
//! - **prior, adversarial**: demos in background A placing on the round peg (same look, other
//!   motion).
//!
//! Every frame carries its ground-truth role and task phase as source fields
//! (`steps/label_role`, `steps/label_phase`), so retrieval quality can be measured in SQL.

use std::path::{Path, PathBuf};

use bytes::Bytes;
use rayon::prelude::*;
use serde::Serialize;
use serde_json::{json, Value};

use super::expert::{Expert, Phase};
use super::look::Scene;
use super::world::{Background, World, MAX_STEPS, ROUND_PEG, SQUARE_PEG, STATE_DIM};
use crate::sources::example::ExampleBuilder;
use crate::sources::tfds::{features_dict, VersionDirWriter, WriteError};

/// Errors writing the scenario.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot encode a frame: {0}")]
    Image(String),
    #[error(transparent)]
    Libero(#[from] super::libero::LiberoError),
}

/// An episode's role in the study.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Target,
    Useful,
    Adversarial,
}

impl Role {
    /// Label stored in the data.
    pub fn name(self) -> &'static str {
        match self {
            Role::Target => "target",
            Role::Useful => "useful",
            Role::Adversarial => "adversarial",
        }
    }

    fn setup(self) -> (Background, (f32, f32), &'static str, &'static str) {
        match self {
            Role::Target => (
                Background::A,
                SQUARE_PEG,
                "square",
                "place the nut on the square peg",
            ),
            Role::Useful => (
                Background::B,
                SQUARE_PEG,
                "square",
                "place the nut on the square peg",
            ),
            Role::Adversarial => (
                Background::A,
                ROUND_PEG,
                "round",
                "place the nut on the round peg",
            ),
        }
    }
}

/// How much to generate.
#[derive(Debug, Clone, Serialize)]
pub struct ScenarioOptions {
    pub target: usize,
    pub useful: usize,
    pub adversarial: usize,
    /// Camera size in pixels (square).
    pub size: u32,
    pub seed: u64,
    /// Shards of the prior dataset.
    pub prior_shards: usize,
    /// How the two environments look (the demo's: [`Scene::Peg`]).
    pub scene: Scene,
}

impl ScenarioOptions {
    /// The paper's composition: 10 target, 200 useful, 200 adversarial demos.
    pub fn full(seed: u64) -> Self {
        ScenarioOptions {
            target: 10,
            useful: 200,
            adversarial: 200,
            size: 128,
            seed,
            prior_shards: 8,
            scene: Scene::Peg,
        }
    }

    /// A fifth of the prior, for a demo that finishes in minutes on 2 cores.
    pub fn small(seed: u64) -> Self {
        ScenarioOptions {
            target: 10,
            useful: 40,
            adversarial: 40,
            size: 128,
            seed,
            prior_shards: 4,
            scene: Scene::Peg,
        }
    }
}

/// One recorded episode.
pub struct Episode {
    pub role: Role,
    pub seed: u64,
    pub frames: Vec<Vec<u8>>,
    pub states: Vec<[f32; STATE_DIM]>,
    pub actions: Vec<[f32; 7]>,
    pub phases: Vec<Phase>,
    pub success: bool,
}

/// Rolls the expert out for one episode of the demo's scene.
pub fn record(role: Role, seed: u64, size: u32) -> Episode {
    record_in(Scene::Peg, role, seed, size)
}

/// Rolls the expert out for one episode in `scene`.
pub fn record_in(scene: Scene, role: Role, seed: u64, size: u32) -> Episode {
    let (bg, target, _, _) = role.setup();
    let mut world = World::with_look(bg, scene.look(bg), size, size);
    let mut state = world.reset(seed);
    let mut expert = Expert::new(seed, target);
    let mut ep = Episode {
        role,
        seed,
        frames: vec![],
        states: vec![],
        actions: vec![],
        phases: vec![],
        success: false,
    };
    for _ in 0..MAX_STEPS {
        let (action, phase) = expert.act(&world.state);
        ep.frames.push(world.render());
        ep.states.push(state);
        ep.actions.push(action);
        ep.phases.push(phase);
        let r = world.step(&action);
        state = r.state;
        if r.done {
            ep.success = r.success;
            break;
        }
    }
    ep
}

fn png(rgb: &[u8], size: u32) -> Result<Bytes, ScenarioError> {
    let mut out = Vec::new();
    let enc = image::codecs::png::PngEncoder::new(&mut out);
    image::ImageEncoder::write_image(enc, rgb, size, size, image::ExtendedColorType::Rgb8)
        .map_err(|e| ScenarioError::Image(e.to_string()))?;
    Ok(Bytes::from(out))
}

fn example(ep: &Episode, size: u32) -> Result<Vec<u8>, ScenarioError> {
    let (bg, _, peg, instruction) = ep.role.setup();
    let t = ep.frames.len();
    let mut b = ExampleBuilder::new();
    let images = ep
        .frames
        .iter()
        .map(|f| png(f, size))
        .collect::<Result<Vec<_>, _>>()?;
    b.bytes("steps/observation/image", images)
        .floats(
            "steps/observation/state",
            ep.states.iter().flatten().copied().collect(),
        )
        .floats(
            "steps/action",
            ep.actions.iter().flatten().copied().collect(),
        )
        .floats(
            "steps/reward",
            (0..t)
                .map(|i| (i + 1 == t && ep.success) as u8 as f32)
                .collect(),
        )
        .floats("steps/discount", vec![1.0; t])
        .ints("steps/is_first", (0..t).map(|i| (i == 0) as i64).collect())
        .ints(
            "steps/is_last",
            (0..t).map(|i| (i + 1 == t) as i64).collect(),
        )
        .ints(
            "steps/is_terminal",
            (0..t).map(|i| (i + 1 == t) as i64).collect(),
        )
        .bytes(
            "steps/language_instruction",
            vec![Bytes::from_static(instruction.as_bytes()); t],
        )
        .bytes(
            "steps/label_role",
            vec![Bytes::from_static(ep.role.name().as_bytes()); t],
        )
        .bytes(
            "steps/label_phase",
            ep.phases
                .iter()
                .map(|p| Bytes::from_static(p.name().as_bytes()))
                .collect(),
        )
        .bytes(
            "episode_metadata/role",
            vec![Bytes::from_static(ep.role.name().as_bytes())],
        )
        .bytes(
            "episode_metadata/background",
            vec![Bytes::from_static(bg.name().as_bytes())],
        )
        .bytes(
            "episode_metadata/target_peg",
            vec![Bytes::from_static(peg.as_bytes())],
        )
        .ints("episode_metadata/seed", vec![ep.seed as i64])
        .ints("episode_metadata/success", vec![ep.success as i64]);
    Ok(b.encode())
}

fn leaf(class: &str, body: Value, doc: &str) -> Value {
    let mut v = json!({ "pythonClassName": format!("tensorflow_datasets.core.features.{class}") });
    let obj = v.as_object_mut().expect("object");
    for (k, x) in body.as_object().expect("object") {
        obj.insert(k.clone(), x.clone());
    }
    obj.insert("description".into(), doc.into());
    v
}

/// The scenario's `features.json` tree.
pub fn features_json(size: u32) -> Value {
    let tensor = |n: usize, dtype: &str| json!({"tensor": {"shape": {"dimensions": [n.to_string()]}, "dtype": dtype, "encoding": "none"}});
    let scalar = |dtype: &str| json!({"tensor": {"shape": {}, "dtype": dtype, "encoding": "none"}});
    let text = || json!({"text": {}});
    let steps = features_dict(json!({
        "observation": features_dict(json!({
            "image": leaf("image_feature.Image", json!({"image": {"shape": {"dimensions": [size.to_string(), size.to_string(), "3"]}, "dtype": "uint8", "encodingFormat": "png"}}), "Top-down camera."),
            "state": leaf("tensor_feature.Tensor", tensor(STATE_DIM, "float32"), "Gripper x, y, z (0), closed (0/1), nut x, y, angle."),
        })),
        "action": leaf("tensor_feature.Tensor", tensor(7, "float32"), "Gripper dx, dy, dz, droll, dpitch, dyaw (0), gripper (+1 close, -1 open)."),
        "reward": leaf("scalar.Scalar", scalar("float32"), "1 on the last step of a successful episode."),
        "discount": leaf("scalar.Scalar", scalar("float32"), "Always 1."),
        "is_first": leaf("scalar.Scalar", scalar("bool"), "True on the first step."),
        "is_last": leaf("scalar.Scalar", scalar("bool"), "True on the last step."),
        "is_terminal": leaf("scalar.Scalar", scalar("bool"), "True on the last step."),
        "language_instruction": leaf("text_feature.Text", text(), "The task."),
        "label_role": leaf("text_feature.Text", text(), "Ground truth: target, useful or adversarial."),
        "label_phase": leaf("text_feature.Text", text(), "Ground truth: approach, grasp, transport or place."),
    }));
    features_dict(json!({
        "steps": {"pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset", "sequence": {"feature": steps, "length": "-1"}},
        "episode_metadata": features_dict(json!({
            "role": leaf("text_feature.Text", text(), "target, useful or adversarial."),
            "background": leaf("text_feature.Text", text(), "Environment look: A or B."),
            "target_peg": leaf("text_feature.Text", text(), "Peg the expert places on: square or round."),
            "seed": leaf("scalar.Scalar", scalar("int64"), "Simulator seed of the episode."),
            "success": leaf("scalar.Scalar", scalar("bool"), "Nut released on the square peg."),
        })),
    }))
}

/// What was written.
#[derive(Debug, Clone, Serialize)]
pub struct ScenarioReport {
    pub target_dir: PathBuf,
    pub prior_dir: PathBuf,
    /// The target set again, as LIBERO-layout HDF5 (images upside down, opengl convention).
    pub target_libero: PathBuf,
    pub episodes: usize,
    pub frames: usize,
    pub contact_sheet: PathBuf,
}

fn write_tfds(
    dir: &Path,
    name: &str,
    shards: &[Vec<Vec<u8>>],
    size: u32,
) -> Result<(), ScenarioError> {
    let mut out = VersionDirWriter::create(dir, name, shards.len())?;
    for records in shards {
        out.write_shard(records)?;
    }
    out.finish(
        &features_json(size),
        "flowret.sim.scenario",
        "flowret peg world",
    )?;
    Ok(())
}

/// File name of the LIBERO-layout copy of the target set (LIBERO's `<task>_demo.hdf5`).
pub const LIBERO_TARGET_FILE: &str = "PEG_WORLD_place_the_nut_on_the_square_peg_demo.hdf5";

/// Columns of the contact sheet: frames evenly spaced through one episode.
const SHEET_COLUMNS: usize = 6;

/// A PNG grid: one row per role (target, useful, adversarial), frames across one episode.
fn contact_sheet(path: &Path, rows: &[&Episode], size: u32) -> Result<(), ScenarioError> {
    let (w, h) = (size * SHEET_COLUMNS as u32, size * rows.len() as u32);
    let mut sheet = image::RgbImage::new(w, h);
    for (r, ep) in rows.iter().enumerate() {
        for c in 0..SHEET_COLUMNS {
            let t = (c * (ep.frames.len() - 1)) / (SHEET_COLUMNS - 1);
            let f = &ep.frames[t];
            for y in 0..size {
                for x in 0..size {
                    let i = ((y * size + x) * 3) as usize;
                    sheet.put_pixel(
                        c as u32 * size + x,
                        r as u32 * size + y,
                        image::Rgb([f[i], f[i + 1], f[i + 2]]),
                    );
                }
            }
        }
    }
    sheet
        .save(path)
        .map_err(|e| ScenarioError::Image(e.to_string()))
}

/// Episodes rolled out and encoded at once while a shard is written: enough to keep every
/// core busy, few enough that memory does not grow with the dataset (an episode of 66 frames
/// at 128x128 holds ~3 MB of raw frames and ~1 MB of PNG).
const EPISODES_PER_BATCH: usize = 64;

/// Writes `<out>/peg_world_target/1.0.0/` and `<out>/peg_world_prior/1.0.0/` (useful and
/// adversarial demos interleaved, so every prior shard holds both) and `<out>/contact_sheet.png`.
///
/// Episodes are rolled out, encoded and written a batch at a time, so memory stays bounded
/// whatever the counts; the bytes are the same as writing them all at once.
pub fn write(out: &Path, o: &ScenarioOptions) -> Result<ScenarioReport, ScenarioError> {
    // Seeds are fixed per (role, index), so the data do not depend on thread count or order.
    let seed_of = |role: u64, i: usize| {
        o.seed
            .wrapping_mul(1_000_003)
            .wrapping_add(role * 100_000 + i as u64)
    };
    let target_specs: Vec<(Role, u64)> = (0..o.target)
        .map(|i| (Role::Target, seed_of(0, i)))
        .collect();
    let prior_specs: Vec<(Role, u64)> = (0..o.useful.max(o.adversarial))
        .flat_map(|i| {
            let mut v = vec![];
            if i < o.useful {
                v.push((Role::Useful, seed_of(1, i)));
            }
            if i < o.adversarial {
                v.push((Role::Adversarial, seed_of(2, i)));
            }
            v
        })
        .collect();
    // The target set is small (its episodes also go to the LIBERO file): kept whole.
    let target_eps: Vec<Episode> = target_specs
        .par_iter()
        .map(|(role, seed)| record_in(o.scene, *role, *seed, o.size))
        .collect();
    let target_records: Vec<Vec<u8>> = target_eps
        .par_iter()
        .map(|e| example(e, o.size))
        .collect::<Result<_, _>>()?;
    let mut frames: usize = target_eps.iter().map(|e| e.frames.len()).sum();

    let target_dir = out.join("peg_world_target/1.0.0");
    let prior_dir = out.join("peg_world_prior/1.0.0");
    write_tfds(&target_dir, "peg_world_target", &[target_records], o.size)?;

    let per = prior_specs.len().div_ceil(o.prior_shards.max(1)).max(1);
    let shards: Vec<&[(Role, u64)]> = prior_specs.chunks(per).collect();
    let mut prior = VersionDirWriter::create(&prior_dir, "peg_world_prior", shards.len())?;
    for shard in &shards {
        let mut failure = None;
        let mut shard_frames = 0usize;
        let records = shard.chunks(EPISODES_PER_BATCH).flat_map(|batch| {
            let encoded: Vec<Result<(usize, Vec<u8>), ScenarioError>> = batch
                .par_iter()
                .map(|(role, seed)| {
                    let ep = record_in(o.scene, *role, *seed, o.size);
                    Ok((ep.frames.len(), example(&ep, o.size)?))
                })
                .collect();
            let mut ok = Vec::with_capacity(encoded.len());
            for r in encoded {
                match r {
                    Ok((n, rec)) if failure.is_none() => {
                        shard_frames += n;
                        ok.push(rec);
                    }
                    Ok(_) => {}
                    Err(e) => {
                        failure.get_or_insert(e);
                    }
                }
            }
            ok
        });
        prior.write_shard(records)?;
        if let Some(e) = failure {
            return Err(e);
        }
        frames += shard_frames;
    }
    prior.finish(
        &features_json(o.size),
        "flowret.sim.scenario",
        "flowret peg world",
    )?;

    // The contact sheet's rows: the first episode of each role, rolled out again (an episode
    // is a pure function of its role, seed and size).
    let first = |role: Role| {
        target_specs
            .iter()
            .chain(&prior_specs)
            .find(|(r, _)| *r == role)
            .map(|(r, seed)| record_in(o.scene, *r, *seed, o.size))
    };
    let sheet_eps: Vec<Episode> = [Role::Target, Role::Useful, Role::Adversarial]
        .into_iter()
        .filter_map(first)
        .collect();
    let libero_dir = out.join("libero");
    std::fs::create_dir_all(&libero_dir).map_err(|source| ScenarioError::Io {
        path: libero_dir.clone(),
        source,
    })?;
    let target_demos: Vec<super::libero::Demo<'_>> = target_eps
        .iter()
        .map(|e| super::libero::Demo {
            frames: &e.frames,
            states: &e.states,
            actions: &e.actions,
            success: e.success,
        })
        .collect();
    let libero_file = libero_dir.join(LIBERO_TARGET_FILE);
    super::libero::write(&libero_file, &target_demos, o.size, Role::Target.setup().3)?;
    let contact = out.join("contact_sheet.png");
    if !sheet_eps.is_empty() {
        contact_sheet(&contact, &sheet_eps.iter().collect::<Vec<_>>(), o.size)?;
    }
    Ok(ScenarioReport {
        target_dir,
        prior_dir,
        target_libero: libero_file,
        episodes: target_specs.len() + prior_specs.len(),
        frames,
        contact_sheet: contact,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn experts_succeed_at_their_own_task_with_pauses_and_varied_lengths() {
        let mut lengths = Vec::new();
        let mut paused = 0;
        for seed in 0..20 {
            let t = record(Role::Target, seed, 32);
            assert!(
                t.success,
                "target expert places on the square peg (seed {seed})"
            );
            let a = record(Role::Adversarial, seed, 32);
            assert!(!a.success, "adversarial expert places on the round peg");
            assert!(t.phases.contains(&Phase::Transport) && t.phases.last() == Some(&Phase::Place));
            paused += t
                .actions
                .windows(3)
                .filter(|w| w.iter().all(|a| a[0] == 0.0 && a[1] == 0.0))
                .count();
            lengths.push(t.frames.len());
        }
        assert!(paused > 0, "some demos pause");
        assert!(
            lengths.iter().min() < lengths.iter().max(),
            "episode lengths vary: {lengths:?}"
        );
    }

    #[test]
    fn every_scene_moves_alike_and_looks_otherwise() {
        let demo = record(Role::Useful, 4, 32);
        for scene in Scene::ALL.into_iter().filter(|s| *s != Scene::Peg) {
            let ep = record_in(scene, Role::Useful, 4, 32);
            assert_eq!(
                (&ep.states, &ep.actions, &ep.phases),
                (&demo.states, &demo.actions, &demo.phases),
                "{scene:?}: the same motion"
            );
            assert_ne!(ep.frames, demo.frames, "{scene:?}: other pictures");
        }
        assert_eq!(
            record_in(Scene::Peg, Role::Useful, 4, 32).frames,
            demo.frames
        );
    }

    #[test]
    fn same_seed_same_episode() {
        let a = record(Role::Useful, 9, 32);
        let b = record(Role::Useful, 9, 32);
        assert_eq!(
            (a.frames, a.actions, a.states),
            (b.frames, b.actions, b.states)
        );
    }
}
