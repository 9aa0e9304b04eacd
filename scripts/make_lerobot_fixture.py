#!/usr/bin/env python3
"""Writes data/fixtures/lerobot/images/, a LeRobot v3.0 dataset written by lerobot itself
(`LeRobotDataset.create`, `add_frame`, `save_episode`, `finalize`), cameras stored as images,
plus golden.json: each frame's state and action as given to the writer and the SHA-256 of the
RGB pixels it was given (PNG is lossless, so a reader must decode exactly these).

    python3 scripts/make_lerobot_fixture.py      # needs: pip install lerobot==0.4.4

Three episodes (7, 5 and 9 frames) of two tasks at 15 fps; a 24x32 camera `observation.images.front`;
`observation.state` (4), `action` (3), `next.reward`, and `observation.effort` (2), a feature
with no canonical column that a reader keeps under its own name.
"""
import hashlib
import json
import os
import shutil

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "data", "fixtures", "lerobot")
FPS = 15
H, W = 24, 32
EPISODES = [(7, "pick up the red block"), (5, "open the drawer"), (9, "pick up the red block")]


def main():
    root = os.path.join(OUT, "images")
    shutil.rmtree(root, ignore_errors=True)
    features = {
        "observation.images.front": {"dtype": "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "gripper"]},
        "action": {"dtype": "float32", "shape": (3,), "names": ["dx", "dy", "dz"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "observation.effort": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create("flowret/fixture", FPS, features, root=root, use_videos=False)
    rng = np.random.default_rng(7)
    golden = []
    for e, (length, task) in enumerate(EPISODES):
        for t in range(length):
            yy, xx = np.mgrid[0:H, 0:W]
            pixels = np.stack(
                [(xx * 8 + t * 5) % 256, (yy * 10 + e * 40) % 256, rng.integers(0, 256, (H, W))], axis=-1
            ).astype(np.uint8)
            state = rng.standard_normal(4).astype(np.float32)
            action = rng.standard_normal(3).astype(np.float32)
            ds.add_frame({
                "observation.images.front": pixels,
                "observation.state": state,
                "action": action,
                "next.reward": np.array([float(t == length - 1)], np.float32),
                "observation.effort": rng.standard_normal(2).astype(np.float32),
                "task": task,
            })
            golden.append({
                "episode_index": e,
                "frame_index": t,
                "task": task,
                "state": state.tolist(),
                "action": action.tolist(),
                "pixels_sha256": hashlib.sha256(pixels.tobytes()).hexdigest(),
            })
        ds.save_episode()
    ds.finalize()
    shutil.rmtree(os.path.join(root, "images"), ignore_errors=True)
    with open(os.path.join(OUT, "images.golden.json"), "w") as f:
        json.dump({"fps": FPS, "height": H, "width": W, "frames": golden}, f, indent=1)


if __name__ == "__main__":
    main()
