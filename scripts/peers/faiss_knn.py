#!/usr/bin/env python3
"""The peer of `flowret bench knn`: exact nearest-target search with FAISS (IndexFlatL2, k = 1).

Two modes, both ending with one JSON object on stdout:

  --n N --m M --d D --seed S --write-parquet DIR
      draws N prior and M target vectors of D float32 (NumPy's PCG64 generator, standard
      normal) and writes DIR/prior.parquet and DIR/target.parquet, each with one column `z`
      (FixedSizeList<Float32, D>), the layout flowret's embeddings use.

  --prior-parquet P --target-parquet T [--column z] [--threads T] [--repeat R] [--out F.npy]
      times FAISS's search of every prior vector's nearest target on T threads (the best of R
      runs, index building included, as flowret packs its targets inside its timed call) and
      writes each prior vector's Euclidean distance to F.npy (float32), for flowret to compare
      element by element.

Fields: peer, threads, n, m, d, seconds, pairs_per_s, gflops, checksum (the sum of the
distances, in float64).
"""

import argparse
import json
import os
import sys
import time


def read_vectors(path, column):
    import numpy as np
    import pyarrow.parquet as pq

    table = pq.read_table(path, columns=[column])
    chunks = table.column(column).chunks
    if not chunks:
        sys.exit(f"{path}: no rows in column {column}")
    width = chunks[0].type.list_size
    parts = [c.flatten().to_numpy(zero_copy_only=False) for c in chunks]
    flat = np.concatenate(parts).astype(np.float32, copy=False)
    return np.ascontiguousarray(flat.reshape(-1, width))


def write_vectors(path, vectors):
    import pyarrow as pa
    import pyarrow.parquet as pq

    d = vectors.shape[1]
    values = pa.array(vectors.reshape(-1), type=pa.float32())
    column = pa.FixedSizeListArray.from_arrays(values, d)
    pq.write_table(pa.table({"z": column}), path)


def draw(args):
    import numpy as np

    rng = np.random.Generator(np.random.PCG64(args.seed))
    prior = rng.standard_normal((args.n, args.d), dtype=np.float32)
    target = rng.standard_normal((args.m, args.d), dtype=np.float32)
    os.makedirs(args.write_parquet, exist_ok=True)
    write_vectors(os.path.join(args.write_parquet, "prior.parquet"), prior)
    write_vectors(os.path.join(args.write_parquet, "target.parquet"), target)
    return {"peer": "numpy", "n": args.n, "m": args.m, "d": args.d, "seed": args.seed,
            "written": args.write_parquet}


def search(args):
    import faiss
    import numpy as np

    faiss.omp_set_num_threads(args.threads)
    prior = read_vectors(args.prior_parquet, args.column)
    target = read_vectors(args.target_parquet, args.column)
    if prior.shape[1] != target.shape[1]:
        sys.exit(f"prior vectors have {prior.shape[1]} elements, targets {target.shape[1]}")
    n, d = prior.shape
    m = target.shape[0]
    best = float("inf")
    squared = None
    for _ in range(max(1, args.repeat)):
        start = time.perf_counter()
        index = faiss.IndexFlatL2(d)
        index.add(target)
        squared, _ = index.search(prior, 1)
        best = min(best, time.perf_counter() - start)
    # FAISS reports squared distances, from the |x|^2 + |y|^2 - 2xy expansion: clamp its
    # rounding below zero before the root.
    distance = np.sqrt(np.maximum(squared[:, 0], 0.0)).astype(np.float32)
    if args.out:
        np.save(args.out, distance)
    return {
        "peer": f"faiss {faiss.__version__}",
        "threads": args.threads,
        "n": n,
        "m": m,
        "d": d,
        "seconds": best,
        "pairs_per_s": n * m / best,
        "gflops": 2.0 * n * m * d / best / 1e9,
        "checksum": float(distance.astype(np.float64).sum()),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=200_000)
    p.add_argument("--m", type=int, default=2_000)
    p.add_argument("--d", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--write-parquet")
    p.add_argument("--prior-parquet")
    p.add_argument("--target-parquet")
    p.add_argument("--column", default="z")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--out")
    args = p.parse_args()
    if args.write_parquet:
        result = draw(args)
    elif args.prior_parquet and args.target_parquet:
        result = search(args)
    else:
        p.error("give --write-parquet DIR, or --prior-parquet and --target-parquet")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
