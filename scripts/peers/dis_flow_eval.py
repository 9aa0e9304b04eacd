#!/usr/bin/env python3
"""The peer of `flowret bench flow` and `flowret flow-eval`: OpenCV's DIS optical flow on
ground-truth pairs, on one thread.

  --pairs DIR [--size WxH] [--preset ultrafast|fast|medium] [--repeat R]

Pairs are found as flowret finds them: `<stem>-img0.<ext>` with `<stem>-img1.<ext>` and
`<stem>-gt.flo` (FlyingChairs), or `<stem>_img1.<ext>` with `<stem>_img2.<ext>` and
`<stem>_flow.flo` (mmflow), names sorted. Frames are read as grayscale and, with --size,
resized by area averaging where a side shrinks (INTER_AREA) and bilinearly where it grows; the
ground truth is resized bilinearly and its vectors scaled to the new pixel size, and pixels
whose truth is unknown (|u| or |v| >= 1e9, the .flo convention) are left out of the error.

Prints one JSON object: peer, preset, pairs, width, height, mean_epe (null without ground
truth), epe_per_pair, pairs_per_s (the estimator alone, the best of R passes over every pair),
threads.
"""

import argparse
import json
import os
import sys
import time

FLO_MAGIC = 202021.25
UNKNOWN_FLOW = 1e9
PRESETS = ("ultrafast", "fast", "medium")


def read_flo(path):
    import numpy as np

    with open(path, "rb") as f:
        header = np.fromfile(f, np.float32, 1)
        if header.size != 1 or header[0] != FLO_MAGIC:
            sys.exit(f"{path}: not a .flo file (bad magic)")
        w, h = (int(x) for x in np.fromfile(f, np.int32, 2))
        data = np.fromfile(f, np.float32, 2 * w * h)
    if data.size != 2 * w * h:
        sys.exit(f"{path}: truncated: {data.size} of {2 * w * h} values")
    return data.reshape(h, w, 2)


def find_pairs(directory):
    names = sorted(os.listdir(directory))
    present = set(names)
    pairs = []
    for first, second, truth in (("-img0.", "-img1.", "-gt.flo"), ("_img1.", "_img2.", "_flow.flo")):
        for name in names:
            if first not in name:
                continue
            stem, ext = name.rsplit(first, 1)
            other = f"{stem}{second}{ext}"
            if other in present:
                pairs.append((os.path.join(directory, name), os.path.join(directory, other),
                              os.path.join(directory, f"{stem}{truth}")))
    if not pairs:
        sys.exit(f"{directory}: no image pairs (*-img0/*-img1 or *_img1/*_img2) found")
    return pairs


def resize_gray(img, size, cv2):
    if size is None:
        return img
    w, h = size
    shrinking = w <= img.shape[1] and h <= img.shape[0]
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


def load(pairs, size, cv2):
    import numpy as np

    jobs = []
    for a, b, gt in pairs:
        ga = cv2.imread(a, cv2.IMREAD_GRAYSCALE)
        gb = cv2.imread(b, cv2.IMREAD_GRAYSCALE)
        if ga is None or gb is None:
            sys.exit(f"{a if ga is None else b}: cannot read image")
        ga, gb = resize_gray(ga, size, cv2), resize_gray(gb, size, cv2)
        if ga.shape != gb.shape:
            sys.exit(f"{a} is {ga.shape[1]}x{ga.shape[0]} but {b} is {gb.shape[1]}x{gb.shape[0]}")
        truth = None
        if os.path.exists(gt):
            flow = read_flo(gt)
            h, w = ga.shape
            if flow.shape[:2] != (h, w):
                sx, sy = w / flow.shape[1], h / flow.shape[0]
                unknown = (np.abs(flow) >= UNKNOWN_FLOW).any(axis=2).astype(np.uint8)
                flow = cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)
                flow[..., 0] *= sx
                flow[..., 1] *= sy
                if unknown.any():
                    touched = cv2.resize(unknown, (w, h), interpolation=cv2.INTER_NEAREST)
                    flow[touched > 0] = UNKNOWN_FLOW
            truth = flow
        jobs.append((ga, gb, truth))
    return jobs


def mean_epe(flow, truth):
    import numpy as np

    known = (np.abs(truth) < UNKNOWN_FLOW).all(axis=2)
    if not known.any():
        return None
    err = np.sqrt(((flow - truth) ** 2).sum(axis=2))
    return float(err[known].mean())


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", required=True)
    p.add_argument("--size", help="WxH")
    p.add_argument("--preset", default="medium", choices=PRESETS)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()

    import cv2

    cv2.setNumThreads(1)
    size = None
    if args.size:
        try:
            w, h = (int(x) for x in args.size.lower().split("x"))
        except ValueError:
            p.error(f"--size {args.size}: expected WxH")
        size = (w, h)
    jobs = load(find_pairs(args.pairs), size, cv2)
    preset = {
        "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
        "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
        "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    }[args.preset]
    dis = cv2.DISOpticalFlow_create(preset)
    best, flows = float("inf"), []
    for _ in range(max(1, args.repeat)):
        start = time.perf_counter()
        flows = [dis.calc(a, b, None) for a, b, _ in jobs]
        best = min(best, time.perf_counter() - start)
    epes = [e for e in (mean_epe(f, t) for f, (_, _, t) in zip(flows, jobs) if t is not None)
            if e is not None]
    height, width = jobs[0][0].shape
    print(json.dumps({
        "peer": f"opencv {cv2.__version__} dis",
        "preset": args.preset,
        "pairs": len(jobs),
        "width": width,
        "height": height,
        "mean_epe": sum(epes) / len(epes) if epes else None,
        "epe_per_pair": epes,
        "pairs_per_s": len(jobs) / best,
        "threads": 1,
    }))


if __name__ == "__main__":
    main()
