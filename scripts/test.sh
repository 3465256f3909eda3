#!/usr/bin/env bash
# Every check the project has: formatting, lints, the packages (the car's for arm64,
# cross-built, and the trainer's), and all tests (unit, integration, and end-to-end with
# real processes, the aarch64 services under qemu among them). CI runs exactly this. The VM test of the
# packages under systemd is scripts/test-vm.sh.
set -euo pipefail
cd "$(dirname "$0")/.."

# Each phase's wall time, printed at the end (a failure's too), so that a run that took
# long says where its time went.
phases=()
phase() { # NAME COMMAND...
  local name="$1" start=$SECONDS status=0
  shift
  "$@" || status=$?
  phases+=("$name: $((SECONDS - start)) s")
  return "$status"
}
# A run stopped early (Ctrl-C) also stops the lanes of tests beside the others (below),
# which their sessions of their own keep from the terminal's signals.
lanes=()
on_exit() {
  for lane in "${lanes[@]}"; do
    if kill -0 "$lane" 2>/dev/null; then
      kill -TERM -- "-$lane" 2>/dev/null || true
    fi
  done
  printf "test.sh: %s\n" "${phases[@]}" "all: $SECONDS s" >&2
}
trap on_exit EXIT

phase setup scripts/setup.sh

if cargo fmt --version >/dev/null 2>&1; then
  phase fmt cargo fmt --all -- --check
else
  echo "note: rustfmt is not installed; skipping the formatting check" >&2
fi
if cargo clippy --version >/dev/null 2>&1; then
  phase clippy cargo clippy --workspace --all-targets --profile ci -- -D warnings
else
  echo "note: clippy is not installed; skipping the lint check" >&2
fi
# The car's package for the Jetson, cross-built: the deploy and aarch64 tests check it.
# (The amd64 package, a build of its own, is scripts/test-vm.sh's.) A compiler warning fails
# it: that is the lint of the car's build, without the trainer (clippy's is the full build's).
phase "car package (arm64)" scripts/build-car.sh --target aarch64 --profile ci --deny-warnings
# The end-to-end tests start the service binaries, which `cargo test` alone does not build.
# One build of the binaries and the tests: built apart, the binaries' dependencies resolve
# without the dev-dependencies' features (syn's among them, candle's on half and gemm), and
# some 200 crates were compiled twice. --tests: unit and integration tests; the project has no
# doc tests, and rustdoc would otherwise compile every library once more to find none.
phase build cargo build --workspace --profile ci --bins --tests
# The trainer's package, from the binaries just built: the deploy test checks it.
phase "trainer package" scripts/build-trainer.sh --profile ci --no-build
# The integration tests that mostly wait on the clock (real-time loops, timeouts, the soak:
# together some 330 s here, 57 s of it on the CPU) run in two lanes beside the others, each
# in a session of its own so that the others' load leaves them their share of the CPU (the
# kernel shares it between sessions, not processes). Every other test, a new one too, runs
# in the first lane. The soak's tests, #[ignore]d for a plain `cargo test`, are included.
# Each lane's output follows the first's. (--workspace everywhere: its features, so its
# build.)
beside=("soak teleop vesc_driver gps_driver guard"
  "uplink control_loop car_backend sensors_service systemd_notify car_bringup")
targets="$(cargo metadata --no-deps --format-version 1 | python3 -c '
import json, sys
for p in json.load(sys.stdin)["packages"]:
    for t in p["targets"]:
        if "test" in t["kind"]:
            print(t["name"])')"
first=()
for name in $targets; do
  [[ " ${beside[*]} " == *" $name "* ]] || first+=(--test "$name")
done
logs=()
for tests in "${beside[@]}"; do
  log="$(mktemp)"
  logs+=("$log")
  # shellcheck disable=SC2046 # one --test per name
  setsid cargo test --workspace --profile ci $(printf -- "--test %s " $tests) -- --include-ignored \
    >"$log" 2>&1 &
  lanes+=($!)
done
status=0
phase tests cargo test --workspace --profile ci --lib --bins "${first[@]}" || status=$?
for i in "${!lanes[@]}"; do
  phase "tests beside, lane $((i + 1)), after the others" wait "${lanes[$i]}" || status=$?
  cat "${logs[$i]}"
  rm -f "${logs[$i]}"
done
exit "$status"
