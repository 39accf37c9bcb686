#!/usr/bin/env bash
# Runs the cargo-fuzz targets of fuzz/ (libFuzzer, nightly toolchain, AddressSanitizer):
#   scripts/fuzz.sh                 every target for 600 s each
#   scripts/fuzz.sh TARGET [SECONDS] one target (mcap ros2_cdr protobuf mcap_mapping lerobot_meta
#                                   zarr store; see ingest/src/fuzz_entry.rs for each input layout)
#   scripts/fuzz.sh all SECONDS     every target for SECONDS each
# The working corpus is fuzz/corpus/TARGET (not committed), started from the committed seeds in
# fuzz/seeds/TARGET and, for mcap and lerobot_meta, the shared real files (the MCAP conformance
# suite, rosbag2 bags, the mcap crate's files; the G1 LeRobot metadata). A crash leaves its input in fuzz/artifacts/TARGET/; minimise it with
#   (cd fuzz && cargo +nightly fuzz tmin -O TARGET artifacts/TARGET/crash-…)
# and commit the result to fuzz/regressions/TARGET/, which `cargo test` replays on stable.
set -euo pipefail
cd "$(dirname "$0")/.."
ALL=(mcap ros2_cdr protobuf mcap_mapping lerobot_meta zarr store)
which=${1:-all}
secs=${2:-600}
if [ "$which" = all ]; then targets=("${ALL[@]}"); else targets=("$which"); fi
if ! cargo +nightly --version >/dev/null 2>&1; then
  echo "fuzz: the nightly toolchain is needed (rustup toolchain install nightly)" >&2
  exit 2
fi
command -v cargo-fuzz >/dev/null 2>&1 || cargo +nightly install cargo-fuzz --locked
# The shared real files start the working corpora (copied there, never into the repository).
mkdir -p fuzz/corpus/mcap fuzz/corpus/lerobot_meta
if [ -d ../shared/testdata/mcap ] && [ -z "$(ls -A fuzz/corpus/mcap)" ]; then
  find ../shared/testdata/mcap -name '*.mcap' -size -512k -exec cp {} fuzz/corpus/mcap/ \;
fi
if [ -d ../shared/testdata/lerobot/v21-g1/meta ] && [ -z "$(ls -A fuzz/corpus/lerobot_meta)" ]; then
  m=../shared/testdata/lerobot/v21-g1/meta
  { cat "$m/info.json"; printf '\n#####\n'; head -3 "$m/episodes.jsonl"; printf '\n#####\n'
    cat "$m/tasks.jsonl"; printf '\n#####\n'; } > fuzz/corpus/lerobot_meta/v21-g1
fi
cd fuzz
for t in "${targets[@]}"; do
  mkdir -p "corpus/$t" "artifacts/$t"
  echo "fuzz: $t for $secs s" >&2
  rc=0
  cargo +nightly fuzz run -O "$t" "corpus/$t" "seeds/$t" -- \
    -max_total_time="$secs" -rss_limit_mb=2048 -malloc_limit_mb=1024 -timeout=10 \
    -print_final_stats=1 -artifact_prefix="artifacts/$t/" > "artifacts/$t/last-run.log" 2>&1 || rc=$?
  grep -E '^(#[0-9]+[[:space:]]+DONE|==[0-9]+==|stat::|SUMMARY)' "artifacts/$t/last-run.log" >&2 || true
  if [ "$rc" -ne 0 ]; then
    echo "fuzz: $t stopped with exit $rc: see fuzz/artifacts/$t/ (last-run.log and the input)" >&2
    exit 1
  fi
done
