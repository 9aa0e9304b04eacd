#!/usr/bin/env python3
"""A simple flow-retrieval baseline, the peer of `flowret bench scenes`.

For every frame t of the target and prior datasets of a flowret root: OpenCV's DIS optical
flow (medium preset) from t to min(t + k, T - 1) on the grey pictures, the field resized to
side x side by area averaging, PCA (fitted on target and prior together) to `dims`
dimensions; each prior frame's score is its distance to the nearest target frame, and the
ceil(delta * N) nearest prior frames are kept (ties by episode and step). Prints one JSON
object: the kept frames' useful share overall, after the grasp (transport and place) and per
task phase, from the ground-truth labels peg world writes.

    python scripts/peers/flow_pca_baseline.py --root R --target peg_target --prior peg_prior \
        --k 2 --delta 0.35

Needs numpy, pyarrow and opencv-python-headless.
"""

import argparse
import json
import math
import sys

import cv2
import numpy as np
import pyarrow.dataset as pads

ROLE = "steps/label_role"
PHASE = "steps/label_phase"
AFTER_GRASP = ("transport", "place")


def frames(root, dataset):
    """The dataset's frames as (episode_id, step, png bytes, role, phase) rows in key order."""
    t = pads.dataset(f"{root}/frames/dataset={dataset}", format="parquet").to_table(
        columns=["episode_id", "step", "image", ROLE, PHASE]
    )
    rows = list(
        zip(
            t.column("episode_id").to_pylist(),
            t.column("step").to_pylist(),
            [img["bytes"] for img in t.column("image").to_pylist()],
            t.column(ROLE).to_pylist(),
            t.column(PHASE).to_pylist(),
        )
    )
    rows.sort(key=lambda r: (r[0], r[1]))
    return rows


def flow_features(rows, k, side):
    """One pooled flow field per frame, flattened, in the rows' order."""
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    out = np.zeros((len(rows), side * side * 2), dtype=np.float32)
    start = 0
    while start < len(rows):
        end = start
        while end < len(rows) and rows[end][0] == rows[start][0]:
            end += 1
        grey = [
            cv2.imdecode(np.frombuffer(r[2], np.uint8), cv2.IMREAD_GRAYSCALE)
            for r in rows[start:end]
        ]
        n = end - start
        for i in range(n):
            j = min(i + k, n - 1)
            field = dis.calc(grey[i], grey[j], None)
            small = cv2.resize(field, (side, side), interpolation=cv2.INTER_AREA)
            out[start + i] = small.reshape(-1)
        start = end
    return out


def shares(kept_rows):
    """Useful share of the kept prior frames: overall, after the grasp, by phase."""

    def share(rs):
        rs = list(rs)
        return None if not rs else sum(r[3] == "useful" for r in rs) / len(rs)

    phases = sorted({r[4] for r in kept_rows})
    return {
        "retrieved": len(kept_rows),
        "useful_share": share(kept_rows),
        "after_grasp": share(r for r in kept_rows if r[4] in AFTER_GRASP),
        "by_phase": {p: share(r for r in kept_rows if r[4] == p) for p in phases},
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", required=True)
    p.add_argument("--target", default="peg_target")
    p.add_argument("--prior", default="peg_prior")
    p.add_argument("--k", type=int, default=2)
    p.add_argument("--side", type=int, default=32)
    p.add_argument("--dims", type=int, default=32)
    p.add_argument("--delta", type=float, default=0.35)
    args = p.parse_args(argv)
    cv2.setNumThreads(1)

    target = frames(args.root, args.target)
    prior = frames(args.root, args.prior)
    ft = flow_features(target, args.k, args.side)
    fp = flow_features(prior, args.k, args.side)
    both = np.concatenate([ft, fp]).astype(np.float64)
    mean = both.mean(axis=0)
    # PCA by the eigenvectors of the covariance (d x d), the largest first.
    cov = np.cov(both - mean, rowvar=False)
    vals, vecs = np.linalg.eigh(cov)
    basis = vecs[:, np.argsort(vals)[::-1][: args.dims]]
    zt = (ft - mean) @ basis
    zp = (fp - mean) @ basis
    # Nearest target by squared distance, in blocks to bound memory.
    score = np.empty(len(zp))
    tt = (zt**2).sum(axis=1)
    for s in range(0, len(zp), 4096):
        b = zp[s : s + 4096]
        d2 = (b**2).sum(axis=1)[:, None] - 2 * b @ zt.T + tt[None, :]
        score[s : s + 4096] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    kept = math.ceil(args.delta * len(prior))
    order = sorted(range(len(prior)), key=lambda i: (score[i], prior[i][0], prior[i][1]))
    result = shares([prior[i] for i in order[:kept]])
    result.update({"method": "dis-pca", "n_prior": len(prior), "k": args.k})
    json.dump(result, sys.stdout)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
