#!/usr/bin/env python3
"""Runs flowret's stages on a Ray cluster: each sharded stage as N Ray tasks, one
`flowret <stage> --shard i/N` process each, the single-process stages as one task, every
stage after the one before it has finished.

    python deploy/ray/driver.py --root s3://bucket/droid --dataset droid \
        --source /shared/droid/1.0.1 --workers 64 [--address auto]

flowret must be on every node's PATH (or pass --flowret). A task whose process fails is
retried by Ray (max_retries); a retried shard redoes only its unfinished units, and two
tasks on one shard at once leave one ledger record per unit. `--print` lists the commands
without Ray (Ray is imported only to run them).
"""

import argparse
import json
import subprocess
import sys


def stage_commands(args):
    """The pipeline as (stage, [argv, ...]) pairs, in order; sharded stages have one argv per
    worker."""
    f, root, ds, n = args.flowret, args.root, args.dataset, args.workers
    threads = str(args.threads)

    def sharded(*rest):
        return [[f, *rest, "--shard", f"{i}/{n}", "--threads", threads, "--json"] for i in range(n)]

    return [
        ("ingest", sharded("ingest", "--root", root, "--dataset", ds, "--format", "rlds", args.source)),
        ("flow", sharded("flow", "--root", root, "--dataset", ds, "--k", str(args.k))),
        ("train-vae", [[f, "train-vae", "--root", root, "--dataset", ds, "--steps", str(args.vae_steps),
                        "--threads", threads, "--json"]]),
        ("embed", sharded("embed", "--root", root, "--dataset", ds)),
        ("retrieve", [[f, "retrieve", "--root", root, "--target", args.target, "--prior", ds,
                       "--run", args.manifest, "--delta", str(args.delta), "--method", "flow",
                       "--threads", threads, "--json"]]),
        # The policy's samples, sharded; then one training run with the same sample flags,
        # which finds them prepared.
        ("policy-samples", sharded("policy-samples", "--root", root, "--manifest", args.manifest)),
        ("train-policy", [[f, "train-policy", "--root", root, "--manifest", args.manifest,
                           "--steps", str(args.policy_steps), "--threads", threads, "--json"]]),
    ]


def run_command(argv):
    """Runs one flowret process; returns its JSON summary, raises on failure (Ray retries)."""
    out = subprocess.run(argv, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited with {out.returncode}: {out.stderr.strip()}")
    return json.loads(out.stdout)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", required=True)
    p.add_argument("--dataset", required=True)
    p.add_argument("--source", required=True, help="RLDS version folder every node can read")
    p.add_argument("--target", default="target")
    p.add_argument("--workers", type=int, default=64)
    p.add_argument("--threads", type=int, default=2, help="cores per task")
    p.add_argument("--k", type=int, default=8)
    p.add_argument("--vae-steps", type=int, default=20000)
    p.add_argument("--delta", type=float, default=0.1)
    p.add_argument("--manifest", default="droid-target", help="the retrieval run's name")
    p.add_argument("--policy-steps", type=int, default=20000)
    p.add_argument("--flowret", default="flowret")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start or join locally)")
    p.add_argument("--print", action="store_true", help="print the commands as JSON and exit")
    args = p.parse_args(argv)
    stages = stage_commands(args)
    if args.print:
        print(json.dumps([{"stage": s, "commands": c} for s, c in stages]))
        return 0

    import ray  # only needed to run

    ray.init(address=args.address)
    task = ray.remote(num_cpus=args.threads, max_retries=3)(run_command)
    for stage, commands in stages:
        summaries = ray.get([task.remote(c) for c in commands])
        done = sum(s.get("units_run", 0) for s in summaries)
        print(f"{stage}: {len(commands)} task(s), {done} unit(s) run", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
