#!/usr/bin/env bash
# Installs what the package builds (scripts/build-car.sh, scripts/build-trainer.sh) need,
# from the package registries only:
#   always           cargo-deb (the crate registry), which makes the Debian packages
#   --target aarch64 Debian's rustc-web and cargo-web with the arm64 standard library
#                    (libstd-rust-web-dev:arm64), zig and cargo-zigbuild (their PyPI
#                    wheels, in .venv-zig/: no compiling), and qemu-user-static with the
#                    arm64 C and C++ runtimes (libc6-arm64-cross, libstdc++6-arm64-cross),
#                    which run the aarch64 binaries here, and the aarch64 ONNX Runtime
#                    1.20.1 (its PyPI wheel) in .ort/aarch64/ for the tests
# Safe to run again: it does nothing when all are in place.
set -euo pipefail
cd "$(dirname "$0")/.."
CARGO_DEB_VERSION=3.8.0
CARGO_ZIGBUILD_VERSION=0.24.1
ZIGLANG_VERSION=0.17.1

target=native
[ "${1:-}" = --target ] && target="${2:-native}"

apt_install() {
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup-packaging: installing $* with apt-get" >&2
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >/dev/null
  else
    echo "setup-packaging: needs $* (on Debian: sudo apt-get install $*)" >&2
    exit 1
  fi
}

cargo_install() { # crate version binary
  if ! "$3" --version 2>/dev/null | grep -qF "$2"; then
    echo "setup-packaging: installing $1 $2 from the crate registry" >&2
    cargo install --quiet --locked "$1@$2"
  fi
}

cargo_install cargo-deb "$CARGO_DEB_VERSION" cargo-deb
command -v dpkg-deb >/dev/null 2>&1 || apt_install dpkg-dev

if [ "$target" = aarch64 ]; then
  libdir="$(/usr/bin/rustc --print target-libdir --target aarch64-unknown-linux-gnu 2>/dev/null || true)"
  if ! ls "${libdir:-/nonexistent}"/libstd-*.rlib >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && ! dpkg --print-foreign-architectures | grep -qx arm64; then
      dpkg --add-architecture arm64
    fi
    # bookworm-security carries 1.96, the version whose arm64 standard library matches.
    apt_install rustc-web cargo-web libstd-rust-web-dev:arm64
  fi
  command -v qemu-aarch64-static >/dev/null 2>&1 && [ -e /usr/aarch64-linux-gnu/lib/libstdc++.so.6 ] ||
    apt_install qemu-user-static libc6-arm64-cross libstdc++6-arm64-cross
  if ! .venv-zig/bin/python -m ziglang version 2>/dev/null | grep -qxF "$ZIGLANG_VERSION" ||
    ! .venv-zig/bin/cargo-zigbuild --version 2>/dev/null | grep -qF "$CARGO_ZIGBUILD_VERSION"; then
    echo "setup-packaging: installing zig $ZIGLANG_VERSION and cargo-zigbuild $CARGO_ZIGBUILD_VERSION (their wheels) into .venv-zig" >&2
    rm -rf .venv-zig
    python3 -m venv .venv-zig
    .venv-zig/bin/python -m pip install --quiet --disable-pip-version-check --only-binary=:all: \
      "ziglang==$ZIGLANG_VERSION" "cargo-zigbuild==$CARGO_ZIGBUILD_VERSION"
  fi
fi

# JetPack's age of ONNX Runtime for aarch64, from the wheel for that platform: the tests run
# the aarch64 services on it under qemu.
if [ "$target" = aarch64 ] && [ ! -f .ort/aarch64/libonnxruntime.so.1.20.1 ]; then
  echo "setup-packaging: fetching the aarch64 onnxruntime==1.20.1 wheel for its library" >&2
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  .venv-zig/bin/python -m pip download --quiet --disable-pip-version-check --no-deps \
    --only-binary=:all: --platform manylinux_2_27_aarch64 -d "$tmp" "onnxruntime==1.20.1"
  mkdir -p .ort/aarch64
  .venv-zig/bin/python - "$tmp" .ort/aarch64/libonnxruntime.so.1.20.1.partial <<'PY'
import glob, sys, zipfile
folder, out = sys.argv[1:]
wheel = glob.glob(f"{folder}/onnxruntime-1.20.1-*aarch64.whl")[0]
with zipfile.ZipFile(wheel) as z, open(out, "wb") as f:
    f.write(z.read("onnxruntime/capi/libonnxruntime.so.1.20.1"))
PY
  mv .ort/aarch64/libonnxruntime.so.1.20.1.partial .ort/aarch64/libonnxruntime.so.1.20.1
fi
