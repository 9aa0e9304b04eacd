#!/usr/bin/env bash
# Fuzzes every parser of outside bytes (flowret::fuzz, targets in fuzz/) with libFuzzer under
# AddressSanitizer, each for SECONDS (default 60), starting from seeds that real writers wrote.
# See docs/fuzzing.md.
#
#   scripts/fuzz.sh [SECONDS] [TARGET...]
#
# Needs the nightly toolchain; installs cargo-fuzz from the registry when missing. The first
# run builds the dependency tree with sanitizer instrumentation (30-45 minutes on 2 cores).
# A crash, hang (-timeout) or allocation beyond -malloc_limit_mb stops that target and leaves
# the input under fuzz/artifacts/TARGET/; fix it, then copy the input to fuzz/regressions/TARGET/
# so `cargo test --test fuzz_corpus` runs it on every CI run.
set -uo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-60}"
shift || true
command -v cargo-fuzz >/dev/null 2>&1 || cargo install --locked cargo-fuzz
# Seeds: the corpus test writes them out (and runs every target on them under stable Rust).
FLOWRET_FUZZ_SEED_DIR="$PWD/fuzz/corpus" cargo test --locked --test fuzz_corpus -q || exit 1
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
  mapfile -t targets < <(cargo +nightly fuzz list --fuzz-dir fuzz)
fi
mkdir -p fuzz/logs
failed=0
for t in "${targets[@]}"; do
  echo "== fuzz: $t for ${seconds}s"
  # -timeout: a single input that takes longer is a hang. -rss_limit_mb / -malloc_limit_mb:
  # the 4 MB inputs at most (-max_len) never justify more; an allocation sized by an unchecked
  # length field does. The debug assertions (-a) turn integer overflow into a crash.
  if cargo +nightly fuzz run -a --fuzz-dir fuzz "$t" "fuzz/corpus/$t" -- \
      -max_total_time="$seconds" -max_len=4194304 -timeout=20 \
      -rss_limit_mb=4096 -malloc_limit_mb=2048 -print_final_stats=1 \
      >"fuzz/logs/$t.log" 2>&1; then
    grep -E "stat::number_of_executed_units|stat::peak_rss_mb" "fuzz/logs/$t.log" | sed "s/^/$t: /"
  else
    failed=1
    echo "$t: FAILED (fuzz/logs/$t.log; the input is under fuzz/artifacts/$t/)"
    tail -40 "fuzz/logs/$t.log"
  fi
done
exit "$failed"
