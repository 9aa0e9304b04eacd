#!/usr/bin/env python3
"""Checks that TensorFlow Datasets reads what `flowret demo-data` writes.

    flowret demo-data --out /tmp/pw --scale full
    python3 scripts/verify_peg_world.py /tmp/pw      # needs tensorflow-cpu, tensorflow-datasets

Opens both version folders with tfds.builder_from_directory (TFDS's own reader of
features.json / dataset_info.json), iterates every episode with as_dataset (decoding every PNG
frame) and prints the counts per role. Result on 2026-12-13 (TF 2.22, TFDS 4.9.10, seed 0,
full scale): target 10 episodes / 367 frames, prior 400 episodes / 13,699 frames
(useful 200, adversarial 200), every image 128x128x3.
"""
import collections
import sys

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


if __name__ == "__main__":
    main(sys.argv[1])
