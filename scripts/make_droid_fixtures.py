#!/usr/bin/env python3
"""Writes the DROID RLDS fixtures under data/fixtures/droid/ with the real writer.

Run once (needs tensorflow-cpu + tensorflow-datasets; see scripts/README.md):

    python3 scripts/make_droid_fixtures.py

It defines TFDS builders with DROID's exact feature spec (kpertsch/droid_dataset_builder,
droid/droid.py; 1.0.1 adds the episode metadata read by lerobot's port_droid.py) and lets TFDS
itself serialize the episodes, write the TFRecord shards, features.json and dataset_info.json.
Like the real release, 1.0.0 is named `r2d2_faceblur` and 1.0.1 `droid_101`, both stored in a
folder called `droid/`, so the reader must take the shard prefix from dataset_info.json.

It then reads every shard back with TensorFlow's own reader (tf.data.TFRecordDataset +
tf.train.Example) and writes `golden.json` beside each version: for every record, each key's
kind and values (floats as the float32 on disk, image bytes as sha256), the independent truth
the Rust tests compare against.
"""
import hashlib
import json
import os
import shutil
import sys
import tempfile

import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "data", "fixtures", "droid")
H, W = 180, 320
CAMERAS = ["exterior_image_1_left", "exterior_image_2_left", "wrist_image_left"]


def step_features():
    f64 = lambda n, d: tfds.features.Tensor(shape=(n,), dtype=np.float64, doc=d)
    image = lambda d: tfds.features.Image(shape=(H, W, 3), dtype=np.uint8, encoding_format="jpeg", doc=d)
    return tfds.features.FeaturesDict({
        "observation": tfds.features.FeaturesDict({
            "exterior_image_1_left": image("Exterior camera 1 left viewpoint"),
            "exterior_image_2_left": image("Exterior camera 2 left viewpoint"),
            "wrist_image_left": image("Wrist camera RGB left viewpoint"),
            "cartesian_position": f64(6, "Robot Cartesian state"),
            "gripper_position": f64(1, "Gripper position statae"),
            "joint_position": f64(7, "Joint position state"),
        }),
        "action_dict": tfds.features.FeaturesDict({
            "cartesian_position": f64(6, "Commanded Cartesian position"),
            "cartesian_velocity": f64(6, "Commanded Cartesian velocity"),
            "gripper_position": f64(1, "Commanded gripper position"),
            "gripper_velocity": f64(1, "Commanded gripper velocity"),
            "joint_position": f64(7, "Commanded joint position"),
            "joint_velocity": f64(7, "Commanded joint velocity"),
        }),
        "discount": tfds.features.Scalar(dtype=np.float32, doc="Discount if provided, default to 1."),
        "reward": tfds.features.Scalar(dtype=np.float32, doc="Reward if provided, 1 on final step for demos."),
        "is_first": tfds.features.Scalar(dtype=np.bool_, doc="True on first step of the episode."),
        "is_last": tfds.features.Scalar(dtype=np.bool_, doc="True on last step of the episode."),
        "is_terminal": tfds.features.Scalar(dtype=np.bool_, doc="True on last step of the episode if it is a terminal step, True for demos."),
        "language_instruction": tfds.features.Text(doc="Language Instruction."),
        "language_instruction_2": tfds.features.Text(doc="Alternative Language Instruction."),
        "language_instruction_3": tfds.features.Text(doc="Alternative Language Instruction."),
        "action": tfds.features.Tensor(shape=(7,), dtype=np.float64,
                                       doc="Robot action, consists of [6x joint velocities, 1x gripper position]."),
    })


def frame(rng, t, cam):
    """A smooth picture with a moving square: small as JPEG, different per step and camera."""
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.stack([(xx * 255 // W), (yy * 255 // H), np.full_like(xx, 40 * cam + 20)], -1).astype(np.uint8)
    x0, y0 = 20 + 9 * t + 30 * cam, 40 + 5 * t
    img[y0:y0 + 30, x0:x0 + 30] = rng.integers(0, 255, 3, dtype=np.uint8)
    return img


def episode(rng, idx, steps, success, v101):
    path = f"/data/droid_raw/1.0.1/LAB/{'success' if success else 'failure'}/2023-07-0{idx % 9 + 1}/ep{idx:03d}/trajectory.h5"
    out_steps = []
    cart = rng.normal(size=6)
    for t in range(steps):
        cart = cart + rng.normal(scale=0.01, size=6)
        grip = np.array([rng.uniform()])
        acart = cart + rng.normal(scale=0.005, size=6)
        agrip = np.array([rng.uniform()])
        out_steps.append({
            "observation": {
                **{c: frame(rng, t, k) for k, c in enumerate(CAMERAS)},
                "cartesian_position": cart.copy(),
                "gripper_position": grip,
                "joint_position": rng.normal(size=7),
            },
            "action_dict": {
                "cartesian_position": acart,
                "cartesian_velocity": rng.normal(size=6),
                "gripper_position": agrip,
                "gripper_velocity": rng.normal(size=1),
                "joint_position": rng.normal(size=7),
                "joint_velocity": rng.normal(size=7),
            },
            # As droid.py builds it: np.concatenate((cartesian_position, [gripper_position])).
            "action": np.concatenate([acart, agrip]),
            "discount": 1.0,
            "reward": float(t == steps - 1 and success),
            "is_first": t == 0,
            "is_last": t == steps - 1,
            "is_terminal": t == steps - 1,
            "language_instruction": f"put the marker in the cup {idx}" if idx % 2 == 0 else "",
            "language_instruction_2": "" if idx % 3 else "place the pen into the mug",
            "language_instruction_3": "",
        })
    meta = {"file_path": path, "recording_folderpath": path.replace("trajectory.h5", "recordings/MP4")}
    if v101:
        meta.update({
            "building": "LAB", "collector_id": f"c{idx:04x}", "date": f"2023-07-0{idx % 9 + 1}",
            "task_category": "pick and place",
            "extrinsics_exterior_cam_1": rng.normal(size=6),
            "extrinsics_exterior_cam_2": rng.normal(size=6),
            "extrinsics_wrist_cam": rng.normal(size=6),
            "scene_id": 1000 + idx,
        })
    return path, {"steps": out_steps, "episode_metadata": meta}


def make_builder(name, version, v101, episodes):
    meta = {
        "file_path": tfds.features.Text(doc="Path to the original data file."),
        "recording_folderpath": tfds.features.Text(doc="Path to the folder of recordings."),
    }
    if v101:
        meta.update({
            "building": tfds.features.Text(doc="Building name."),
            "collector_id": tfds.features.Text(doc="Collector id."),
            "date": tfds.features.Text(doc="Date."),
            "task_category": tfds.features.Text(doc="Task category."),
            "extrinsics_exterior_cam_1": tfds.features.Tensor(shape=(6,), dtype=np.float64),
            "extrinsics_exterior_cam_2": tfds.features.Tensor(shape=(6,), dtype=np.float64),
            "extrinsics_wrist_cam": tfds.features.Tensor(shape=(6,), dtype=np.float64),
            "scene_id": tfds.features.Scalar(dtype=np.int32),
        })

    dataset_name = name

    class Builder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
        name = dataset_name
        VERSION = tfds.core.Version(version)
        RELEASE_NOTES = {version: "flowret test fixture with DROID's feature spec."}

        def _info(self):
            return tfds.core.DatasetInfo(builder=self, features=tfds.features.FeaturesDict({
                "steps": tfds.features.Dataset(step_features()),
                "episode_metadata": tfds.features.FeaturesDict(meta),
            }))

        def _split_generators(self, dl_manager):
            return {"train": self._generate_examples()}

        def _generate_examples(self):
            for key, ep in episodes:
                yield key, ep

    return Builder


def golden(version_dir):
    info = json.load(open(os.path.join(version_dir, "dataset_info.json")))
    out = {}
    for f in sorted(os.listdir(version_dir)):
        if ".tfrecord-" not in f:
            continue
        recs = []
        for raw in tf.data.TFRecordDataset(os.path.join(version_dir, f)):
            ex = tf.train.Example.FromString(raw.numpy())
            rec = {}
            for key, feat in ex.features.feature.items():
                kind = feat.WhichOneof("kind")
                vals = getattr(feat, kind).value
                if kind == "bytes_list":
                    if "image" in key:
                        vals = [hashlib.sha256(v).hexdigest() for v in vals]
                    else:
                        vals = [v.decode("utf-8") for v in vals]
                else:
                    vals = [float(v) if kind == "float_list" else int(v) for v in vals]
                rec[key] = {"kind": kind, "values": vals}
            recs.append(rec)
        out[f] = recs
    return {"name": info["name"], "files": out}


def main():
    rng = np.random.default_rng(20240228)
    specs = [
        ("r2d2_faceblur", "1.0.0", False, [5, 3, 6, 4], 2),
        ("droid_101", "1.0.1", True, [4, 5], 1),
    ]
    for name, version, v101, lengths, shards in specs:
        eps = [episode(rng, i, n, i % 2 == 0, v101) for i, n in enumerate(lengths)]
        tmp = tempfile.mkdtemp()
        builder = make_builder(name, version, v101, eps)(data_dir=tmp)
        builder.download_and_prepare(
            download_config=tfds.download.DownloadConfig(num_shards=shards))
        src = os.path.join(tmp, name, version)
        dst = os.path.join(OUT, version)
        shutil.rmtree(dst, ignore_errors=True)
        os.makedirs(dst)
        for f in os.listdir(src):
            shutil.copy(os.path.join(src, f), dst)
        # TFDS can read what it wrote.
        assert sum(1 for _ in builder.as_dataset(split="train")) == len(lengths)
        json.dump(golden(dst), open(os.path.join(dst, "golden.json"), "w"), indent=0)
        print(name, version, "->", sorted(os.listdir(dst)))


if __name__ == "__main__":
    sys.exit(main())
