#!/usr/bin/env python3
"""How much of a peg-world object's motion a root's flows table holds.

For every transport frame of DATASET whose nut moves more than 1 px between t and t + k: the
mean stored flow over the nut's rim (the ring between 45% and 100% of its half side, where a
window sees the nut's edge), against the nut's true displacement from the simulator's state
in the frames table. Prints the medians of speed ratio (|mean flow| / |true|) and direction
cosine, and the mean flow magnitude on the table far (> 0.3 of the frame) from the nut and
the gripper, as JSON: for the whole dataset and per ground-truth role (`steps/label_role`,
when the frames carry it).

    python3 scripts/flow_object_speed.py --root R --dataset peg_target

Needs numpy and pyarrow. Reads the frames and flows tables' Parquet files in place.
"""

import argparse
import glob
import json

import numpy as np
import pyarrow.parquet as pq

# sim::world::NUT_HALF: the nut's half side, in frame units.
NUT_HALF = 0.07
# State layout (sim::scenario): gripper x, y, z, closed, nut x, y, angle.
GRIP_X, GRIP_Y, NUT_X, NUT_Y, NUT_ANGLE = 0, 1, 4, 5, 6
# A frame whose nut moves less than this (pixels of the flow resolution) has no speed to
# compare against.
MIN_MOVE_PX = 1.0
# Pixels at least this far (frame units) from the nut and the gripper, at t and t + k, are
# static table.
FAR = 0.3


def table(root, name, dataset, columns):
    files = sorted(glob.glob(f"{root}/{name}/dataset={dataset}/*.parquet"))
    if not files:
        raise SystemExit(f"{root}/{name}/dataset={dataset}: no Parquet files")
    return pq.read_table(files, columns=columns).to_pylist()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--dataset", required=True)
    a = ap.parse_args()

    frames = {
        (r["episode_id"], r["step"]): r
        for r in table(a.root, "frames", a.dataset, None)
    }
    flows = table(a.root, "flows", a.dataset, ["episode_id", "step", "k_effective", "flow"])
    meta = pq.read_schema(sorted(glob.glob(f"{a.root}/flows/dataset={a.dataset}/*.parquet"))[0]).metadata
    config = json.loads(meta[b"flowret.flow"])
    width, height = config["width"], config["height"]
    gw, gh = config["stored_width"], config["stored_height"]
    ys, xs = np.mgrid[0:gh, 0:gw]
    x, y = (xs + 0.5) / gw, (ys + 0.5) / gh

    groups = {}
    for f in flows:
        r = frames.get((f["episode_id"], f["step"]))
        q = frames.get((f["episode_id"], f["step"] + f["k_effective"]))
        if r is None or q is None or f["k_effective"] == 0:
            continue
        if r["steps/label_phase"] != "transport" or q["steps/label_phase"] != "transport":
            continue
        s, t = r["state"], q["state"]
        want = np.array([(t[NUT_X] - s[NUT_X]) * width, (t[NUT_Y] - s[NUT_Y]) * height])
        norm = np.linalg.norm(want)
        uv = np.asarray(f["flow"], dtype=np.float32).reshape(gh, gw, 2)
        far = np.ones_like(x, dtype=bool)
        for px, py in [(s[NUT_X], s[NUT_Y]), (t[NUT_X], t[NUT_Y]), (s[GRIP_X], s[GRIP_Y]), (t[GRIP_X], t[GRIP_Y])]:
            far &= np.hypot(x - px, y - py) > FAR
        keys = ["all"] + ([r["steps/label_role"]] if "steps/label_role" in r else [])
        ratios, cosines, static = zip(*[groups.setdefault(k, ([], [], [])) for k in keys])
        if far.any():
            for v in static:
                v.append(float(np.linalg.norm(uv[far], axis=-1).mean()))
        if norm <= MIN_MOVE_PX:
            continue
        ca, sa = np.cos(s[NUT_ANGLE]), np.sin(s[NUT_ANGLE])
        rx, ry = x - s[NUT_X], y - s[NUT_Y]
        m = np.maximum(np.abs(ca * rx + sa * ry), np.abs(-sa * rx + ca * ry))
        rim = (m < NUT_HALF) & (m > 0.45 * NUT_HALF)
        if not rim.any():
            continue
        mean = uv[rim].mean(axis=0)
        got = max(float(np.linalg.norm(mean)), 1e-6)
        for v in ratios:
            v.append(got / norm)
        for v in cosines:
            v.append(float(mean @ want) / (got * norm))
    if not groups.get("all", ([],))[0]:
        raise SystemExit(f"{a.root}: no moving transport frames in {a.dataset}")
    out = {}
    for key, (ratios, cosines, static) in sorted(groups.items()):
        out[key] = {
            "frames": len(ratios),
            "speed_ratio_median": float(np.median(ratios)) if ratios else None,
            "direction_cosine_median": float(np.median(cosines)) if cosines else None,
            "static_table_mean_px": float(np.mean(static)) if static else None,
        }
    print(json.dumps({"dataset": a.dataset, "groups": out}))


if __name__ == "__main__":
    main()
