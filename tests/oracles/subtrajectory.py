"""Sub-trajectory FlowRetrieval from its definition (pipelines/retrieve_flow_subtrajectory.sql),
in numpy over the root's embeddings: the target demos' segments, every segment's best
subsequence-DTW window in every prior episode, each prior frame's best covering window, the
top ceil(delta * N). Prints the kept frames in rank order as JSON [episode_id, step, distance],
the distance -1 for a frame no window holds (JSON has no infinity).

usage: subtrajectory.py ROOT MODEL TARGET PRIOR MIN_FLOW DELTA_PPM
"""
import glob
import json
import math
import sys

import numpy as np
import pyarrow.parquet as pq

root, model, target, prior, min_flow, delta_ppm = sys.argv[1:7]
min_flow, delta_ppm = float(min_flow), int(delta_ppm)


def frames(dataset):
    rows = []
    for f in sorted(glob.glob(f"{root}/embeddings/model={model}/dataset={dataset}/*.parquet")):
        t = pq.read_table(f, columns=["split", "episode_id", "step", "z", "max_magnitude", "mean_magnitude"])
        rows += [r for r in t.to_pylist() if r["max_magnitude"] >= np.float32(min_flow)]
    rows.sort(key=lambda r: (r["split"], r["episode_id"], r["step"]))
    episodes = {}
    for r in rows:
        episodes.setdefault((r["split"], r["episode_id"]), []).append(r)
    return rows, episodes


def subsequence_dtw(q, s):
    c = np.sqrt(((q[:, None, :] - s[None, :, :]) ** 2).sum(-1))
    m, n = c.shape
    d = np.zeros((m, n))
    start = np.zeros((m, n), dtype=int)
    d[0] = c[0]
    start[0] = np.arange(n)
    for i in range(1, m):
        d[i, 0] = d[i - 1, 0] + c[i, 0]
        start[i, 0] = start[i - 1, 0]
        for j in range(1, n):
            diag, up, left = d[i - 1, j - 1], d[i - 1, j], d[i, j - 1]
            if diag <= up and diag <= left:
                best, st = diag, start[i - 1, j - 1]
            elif up <= left:
                best, st = up, start[i - 1, j]
            else:
                best, st = left, start[i, j - 1]
            d[i, j] = best + c[i, j]
            start[i, j] = st
    end = int(np.argmin(d[m - 1]))
    return d[m - 1, end] / m, int(start[m - 1, end]), end


target_rows, target_episodes = frames(target)
index = {(r["split"], r["episode_id"], r["step"]): i for i, r in enumerate(target_rows)}
segments = []  # (first target index, vectors)
for key, rows in target_episodes.items():
    mm = np.array([r["mean_magnitude"] for r in rows], dtype=np.float64)
    n = len(rows)
    speed = np.array([mm[max(0, i - 2):i + 3].mean() for i in range(n)])
    median = np.median(speed)
    cut = [speed[i] <= speed[max(0, i - 4):i + 5].min() and speed[i] < 0.5 * median for i in range(n)]
    seg = np.cumsum(cut)
    for s in sorted(set(seg)):
        members = [r for r, g in zip(rows, seg) if g == s]
        first = min(index[(r["split"], r["episode_id"], r["step"])] for r in members)
        segments.append((first, np.array([r["z"] for r in members], dtype=np.float64)))

prior_rows, prior_episodes = frames(prior)
best = {}  # frame key -> (cost, target)
for key, rows in prior_episodes.items():
    zs = np.array([r["z"] for r in rows], dtype=np.float64)
    for first, q in segments:
        cost, a, b = subsequence_dtw(q, zs)
        for r in rows[a:b + 1]:
            k = (r["split"], r["episode_id"], r["step"])
            if k not in best or (cost, first) < best[k]:
                best[k] = (cost, first)

n = len(prior_rows)
kept = (n * delta_ppm + 999999) // 1000000
scored = sorted(
    ((best.get((r["split"], r["episode_id"], r["step"]), (math.inf, 0))[0], r["split"], r["episode_id"], r["step"]) for r in prior_rows)
)
print(json.dumps([[e, s, d if math.isfinite(d) else -1] for d, _, e, s in scored[:kept]]))
