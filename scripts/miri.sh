#!/usr/bin/env bash
# Runs the unit tests of the modules that hold `unsafe` code under Miri (nightly), and the
# rest of what those tests reach. See docs/miri.md for what runs, what cannot and why.
#
#   scripts/miri.sh            the modules whose tests finish under Miri (chunk pool, kernels)
#   scripts/miri.sh FILTER...  only the tests whose path contains a FILTER (model::conv and
#                              flow::dis run too, but do not finish in useful time)
#
# The first run builds the dependency tree for Miri (about 45 minutes on 2 cores); later runs
# take seconds to build.
set -euo pipefail
cd "$(dirname "$0")/.."
rustup component add --toolchain nightly miri rust-src >/dev/null
# Tree Borrows: rayon's crossbeam-epoch breaks the (stricter, still experimental) Stacked
# Borrows rules in code flowret does not own, which would stop every test that uses a pool.
# Isolation off: the chunk pool's tests read a real file.
# Leaks ignored: rayon's global pool is never joined, so its threads outlive `main` by design.
export MIRIFLAGS="${MIRIFLAGS:--Zmiri-tree-borrows -Zmiri-disable-isolation -Zmiri-permissive-provenance -Zmiri-ignore-leaks}"
filters=("$@")
if [ ${#filters[@]} -eq 0 ]; then
  filters=(store::chunk_pool retrieval::kernel)
fi
for f in "${filters[@]}"; do
  echo "== miri: $f"
  cargo +nightly miri test --locked --lib "$f"
done
