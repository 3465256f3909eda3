#!/usr/bin/env bash
# Runs the fuzz targets (fuzz/src/lib.rs) under libFuzzer with cargo fuzz, each for a time,
# from the seeds (fuzz/seeds/TARGET), the inputs that once crashed it (fuzz/regressions/
# TARGET) and the kept corpus (fuzz/corpus/TARGET, where new inputs go). A crash or hang is
# saved in fuzz/artifacts/TARGET/ and named at the end.
#
#   scripts/fuzz.sh [--seconds N] [--jobs J] [TARGET...]   (default: 60 s, 1 job, every target)
#
# Built optimised with debug assertions and overflow checks (but two in dependencies: see
# Cargo.toml), without a sanitizer (the project's code is safe Rust; the C libraries
# underneath, ONNX Runtime and zstd, are not instrumented). cargo-fuzz is installed if
# missing. Each run's libFuzzer log is fuzz/logs/TARGET.log; its last line gives
# executions and coverage.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=60
jobs=1
targets=()
while [ $# -gt 0 ]; do
  case "$1" in
    --seconds) seconds="$2"; shift 2 ;;
    --jobs) jobs="$2"; shift 2 ;;
    -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
    -*) echo "fuzz.sh: unknown option $1" >&2; exit 2 ;;
    *) targets+=("$1"); shift ;;
  esac
done
all=$(sed -n 's/^name = "\(.*\)"$/\1/p' fuzz/Cargo.toml | grep -v '^fastrlap-fuzz$')
if [ ${#targets[@]} -eq 0 ]; then
  read -r -a targets <<<"$(echo $all)"
fi
for t in "${targets[@]}"; do
  if ! grep -qx "$t" <<<"$all"; then
    echo "fuzz.sh: no target $t (targets: $(echo $all))" >&2
    exit 2
  fi
done
scripts/setup.sh
command -v cargo-fuzz >/dev/null 2>&1 || cargo install cargo-fuzz --locked
# cargo fuzz passes unstable flags to rustc; the stable toolchain takes them with this.
export RUSTC_BOOTSTRAP=1
export CARGO_PROFILE_RELEASE_DEBUG_ASSERTIONS=true CARGO_PROFILE_RELEASE_OVERFLOW_CHECKS=true
flags=(--fuzz-dir fuzz --target-dir target/fuzz --features libfuzzer -O -s none)
cargo fuzz build "${flags[@]}"
mkdir -p fuzz/logs
run() {
  local t="$1" rc=0
  mkdir -p "fuzz/corpus/$t" "fuzz/regressions/$t" "fuzz/artifacts/$t"
  cargo fuzz run "${flags[@]}" "$t" "fuzz/corpus/$t" "fuzz/seeds/$t" "fuzz/regressions/$t" -- \
    -max_total_time="$seconds" -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 \
    -artifact_prefix="fuzz/artifacts/$t/" >"fuzz/logs/$t.log" 2>&1 || rc=$?
  echo "$t: exit $rc; $(grep -E '^#[0-9]+' "fuzz/logs/$t.log" | tail -1)"
  return $rc
}
failed=0
running=0
for t in "${targets[@]}"; do
  run "$t" &
  running=$((running + 1))
  if [ "$running" -ge "$jobs" ]; then
    wait -n || failed=1
    running=$((running - 1))
  fi
done
while [ "$running" -gt 0 ]; do
  wait -n || failed=1
  running=$((running - 1))
done
found=$(find fuzz/artifacts -type f 2>/dev/null | sort)
if [ -n "$found" ]; then
  echo "fuzz.sh: inputs that crashed or hung a target (replay: RUSTC_BOOTSTRAP=1 cargo fuzz run ${flags[*]} TARGET FILE):" >&2
  echo "$found" >&2
  exit 1
fi
exit "$failed"
