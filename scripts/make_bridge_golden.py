#!/usr/bin/env python3
"""Writes data/fixtures/bridge_golden.json: the expected values of the real Bridge shards.

    python3 scripts/make_bridge_golden.py ../shared/fixtures/bridge_dataset/1.0.0

Needs no packages: it decodes the shards with the project-independent inspector in
`../shared/tools/inspect_tfrecord.py` (which checks every CRC), and records for every record each
key's kind and values, with image bytes as sha256 and the 512-d language embedding as a sum,
in the same shape as the golden files of scripts/make_droid_fixtures.py. The Rust tests compare
flowret's Parquet output against this file.
"""
import hashlib
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "shared", "tools"))
import inspect_tfrecord as it  # noqa: E402


def main(version_dir):
    info = json.load(open(os.path.join(version_dir, "dataset_info.json")))
    files = {}
    for f in sorted(os.listdir(version_dir)):
        if ".tfrecord-" not in f:
            continue
        recs = []
        for _off, payload in it.records(os.path.join(version_dir, f)):
            ex, _packed = it.parse_example(payload)
            rec = {}
            for key, (kind, vals) in ex.items():
                if kind == "bytes_list":
                    if "image" in key:
                        vals = [hashlib.sha256(v).hexdigest() for v in vals]
                    else:
                        vals = [v.decode("utf-8") for v in vals]
                elif key.endswith("language_embedding"):
                    vals = [len(vals), sum(vals)]
                    kind = "float_list_len_sum"
                rec[key] = {"kind": kind, "values": vals}
            recs.append(rec)
        files[f] = recs
    out = os.path.join(HERE, "..", "data", "fixtures", "bridge_golden.json")
    json.dump({"name": info["name"], "files": files}, open(out, "w"), indent=0)
    print("wrote", out, {f: len(r) for f, r in files.items()})


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join(HERE, "..", "..", "shared", "fixtures", "bridge_dataset", "1.0.0"))
