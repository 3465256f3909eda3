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
# A run stopped early (Ctrl-C) also stops the soak's tests beside the others (below),
# which their session of their own keeps from the terminal's signals.
soak_tests=
on_exit() {
  if [ -n "$soak_tests" ] && kill -0 "$soak_tests" 2>/dev/null; then
    kill -TERM -- "-$soak_tests" 2>/dev/null || true
  fi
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
# The soak's tests mostly wait on the clock, so they run beside the others (which skip them:
# #[ignore]), in a session of their own so that the others' load leaves them their share of
# the CPU. Their output follows the others'. (--workspace: the others' features, so their
# build, not one of its own.)
soak_log="$(mktemp)"
setsid cargo test --workspace --profile ci --test soak -- --include-ignored >"$soak_log" 2>&1 &
soak_tests=$!
tests_status=0
phase tests cargo test --workspace --profile ci --tests || tests_status=$?
soak_status=0
phase "soak tests, after the others" wait "$soak_tests" || soak_status=$?
cat "$soak_log"
rm -f "$soak_log"
[ "$tests_status" = 0 ] && [ "$soak_status" = 0 ]
