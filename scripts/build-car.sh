#!/usr/bin/env bash
# Builds the onboard set (the six services and `fastrlap` without the trainer) and its
# Debian package, target/debian/fastrlap-car_VERSION_ARCH.deb:
#   scripts/build-car.sh                    for this machine: natively on a Jetson, amd64 on a PC
#   scripts/build-car.sh --target aarch64   for a Jetson, from an x86-64 Debian: glibc 2.31 at
#                                           most (JetPack 5 and 6), through Debian's rustc and zig;
#                                           without the GStreamer camera source (V4L2 only)
#   --profile P                             a cargo profile other than release (the tests: ci)
#   --deny-warnings                         a compiler warning fails the build (the tests:
#                                           the lint of the build without the trainer)
# It installs what it needs first (scripts/setup-packaging.sh). Then, on the car:
#   sudo apt install ./fastrlap-car_*.deb
# and link NVIDIA's ONNX Runtime to /usr/local/lib/libonnxruntime.so (docs/car.md).
set -euo pipefail
cd "$(dirname "$0")/.."

target=native
profile=release
deny=()
usage() {
  sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'
}
while [ $# -gt 0 ]; do
  case "$1" in
    --target) target="$2"; shift 2 ;;
    --profile) profile="$2"; shift 2 ;;
    --deny-warnings) deny=(--config 'build.rustflags = ["-D", "warnings"]'); shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "build-car: unknown argument $1" >&2; usage >&2; exit 2 ;;
  esac
done
case "$target" in
  native|aarch64) ;;
  *) echo "build-car: --target is native or aarch64, not $target" >&2; exit 2 ;;
esac

scripts/setup-packaging.sh --target "$target"

packages=(-p fastrlap-sensors -p fastrlap-encoder -p fastrlap-controller -p fastrlap-uplink
  -p fastrlap-recorder -p fastrlap-bridge -p fastrlap)
target_dir="${CARGO_TARGET_DIR:-target}"
if [ "$target" = aarch64 ]; then
  triple=aarch64-unknown-linux-gnu
  # Debian's compiler has the aarch64 standard library; zig links against glibc 2.31.
  # The linker strips (this machine's strip cannot read aarch64 files). cargo-zigbuild is
  # the one in .venv-zig.
  PATH="$PWD/.venv-zig/bin:$PATH" RUSTC=/usr/bin/rustc \
    CARGO_ZIGBUILD_PYTHON_PATH="$PWD/.venv-zig/bin/python" \
    cargo zigbuild --locked --profile "$profile" --target "$triple.2.31" "${deny[@]}" \
    --config "profile.$profile.strip=\"symbols\"" \
    --no-default-features "${packages[@]}" --bins
  out="$target_dir/$triple/$profile"
  # The aarch64 `fastrlap` writes the package's files, under emulation.
  run=(qemu-aarch64-static -L /usr/aarch64-linux-gnu)
  cargo_deb_target=(--target "$triple" --variant aarch64 --no-strip)
else
  # The GStreamer camera source (CSI cameras) where GStreamer's development files are: on
  # JetPack, and where scripts/setup.sh installed Debian's.
  features=()
  if pkg-config --exists gstreamer-1.0 gstreamer-app-1.0 gstreamer-video-1.0 2>/dev/null; then
    features=(--features fastrlap-sensors/gstreamer,fastrlap/gstreamer)
  else
    echo "build-car: no GStreamer development files: building without the GStreamer camera source" >&2
  fi
  cargo build --locked --profile "$profile" "${deny[@]}" --no-default-features "${features[@]}" \
    "${packages[@]}" --bins
  out="$target_dir/$profile"
  run=()
  cargo_deb_target=()
fi

# What the package installs besides the binaries, where cargo-deb looks for them
# (target/release/fastrlap-car/ in cli/Cargo.toml's assets).
stage="$out/fastrlap-car"
rm -rf "$stage"
mkdir -p "$stage/units" "$stage/etc" "$stage/models" "$stage/tracks"
"${run[@]}" "$out/fastrlap" deploy systemd --out "$stage/units" >/dev/null
"${run[@]}" "$out/fastrlap" model random-actor --seed 0 --out "$stage/models/actor-initial.onnx" >/dev/null
cp models/encoder.onnx "$stage/models/encoder.onnx"
cp config/sim.toml "$stage/etc/sim.toml"
cp tracks/*.toml "$stage/tracks/"
# The shipped config with the package's paths: the install's, the services' state and
# cache folders, and NVIDIA's ONNX Runtime where docs/car.md says to put it.
sed -e 's|^library = "[^"]*"\(.*\)$|library = "/usr/local/lib/libonnxruntime.so"   # NVIDIA'"'"'s build for your JetPack, or the onnxruntime wheel'"'"'s: link it here|' \
  -e 's|^# track = "[^"]*"|track = "/usr/share/fastrlap/tracks/outdoor-d.toml"|' \
  -e 's|^# engine_cache = "[^"]*"|engine_cache = "/var/cache/fastrlap/tensorrt"|' \
  -e 's|^model = "../models/encoder.onnx"|model = "/usr/share/fastrlap/models/encoder.onnx"|' \
  -e 's|^spool_dir = "[^"]*"|spool_dir = "/var/lib/fastrlap/spool"|' \
  -e 's|^models_dir = "[^"]*"|models_dir = "/var/lib/fastrlap/models"|' \
  -e 's|^public_key = "[^"]*"|public_key = "actor.pub"|' \
  config/fastrlap.toml > "$stage/etc/fastrlap.toml"
for key in 'track = "/usr/share/' 'library = "/usr/local/lib/' 'engine_cache = "/var/cache/' 'model = "/usr/share/' \
  'spool_dir = "/var/lib/' 'models_dir = "/var/lib/' 'public_key = "actor.pub"'; do
  grep -q "^$key" "$stage/etc/fastrlap.toml" ||
    { echo "build-car: config/fastrlap.toml changed: cannot set $key for the package" >&2; exit 1; }
done

cargo deb --no-build --locked -p fastrlap --profile "$profile" "${cargo_deb_target[@]}" \
  --output "$target_dir/debian/"
