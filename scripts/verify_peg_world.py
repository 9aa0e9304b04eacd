#!/usr/bin/env python3
"""Checks that TensorFlow Datasets and h5py read what `flowret demo-data` writes.

    flowret demo-data --out /tmp/pw --scale full
    python3 scripts/verify_peg_world.py /tmp/pw      # needs tensorflow-cpu, tensorflow-datasets, h5py

Opens both version folders with tfds.builder_from_directory (TFDS's own reader of
features.json / dataset_info.json), iterates every episode with as_dataset (decoding every PNG
frame) and prints the counts per role. Result on 2026-12-13 (TF 2.22, TFDS 4.9.10, seed 0,
full scale): target 10 episodes / 367 frames, prior 400 episodes / 13,699 frames
(useful 200, adversarial 200), every image 128x128x3; h5py reads the LIBERO-layout target
file: 10 demos, 367 frames, problem_info language "place the nut on the square peg",
macros_image_convention b'opengl'.
"""
import collections
import sys

import h5py
import json
import tensorflow_datasets as tfds


def main(out):
    for name in ["peg_world_target", "peg_world_prior"]:
        b = tfds.builder_from_directory(f"{out}/{name}/1.0.0")
        roles = collections.Counter()
        frames = 0
        for ep in b.as_dataset(split="train"):
            roles[ep["episode_metadata"]["role"].numpy().decode()] += 1
            for step in ep["steps"]:
                assert tuple(step["observation"]["image"].shape) == (128, 128, 3)
                frames += 1
        print(name, dict(roles), "frames", frames)
    with h5py.File(f"{out}/libero/PEG_WORLD_place_the_nut_on_the_square_peg_demo.hdf5", "r") as f:
        data = f["data"]
        demos = sorted(data.keys(), key=lambda k: int(k[5:]))
        frames = sum(data[d]["obs/agentview_rgb"].shape[0] for d in demos)
        assert all(data[d]["actions"].shape == (data[d].attrs["num_samples"], 7) for d in demos)
        print("libero", len(demos), "demos", frames, "frames",
              json.loads(data.attrs["problem_info"])["language_instruction"], data.attrs["macros_image_convention"])


if __name__ == "__main__":
    main(sys.argv[1])
