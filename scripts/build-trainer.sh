#!/usr/bin/env bash
# Builds the trainer and its Debian package, target/debian/fastrlap-trainer_VERSION_amd64.deb,
# for the workstation that trains the cars (the machine it runs on):
#   scripts/build-trainer.sh [--profile P]   a cargo profile other than release (the tests: ci)
#                            [--no-build]    package the binaries already in target/P (the
#                                            tests' workspace build), building nothing
# It installs what it needs first (scripts/setup-packaging.sh). Then, on the workstation:
#   sudo apt install ./fastrlap-trainer_*.deb
# and link the onnxruntime wheel's library to /usr/local/lib/libonnxruntime.so (docs/car.md).
set -euo pipefail
cd "$(dirname "$0")/.."

profile=release
build=1
usage() {
  sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'
}
while [ $# -gt 0 ]; do
  case "$1" in
    --profile) profile="$2"; shift 2 ;;
    --no-build) build=0; shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "build-trainer: unknown argument $1" >&2; usage >&2; exit 2 ;;
  esac
done

scripts/setup-packaging.sh
out="${CARGO_TARGET_DIR:-target}/$profile"
# `fastrlap` with its trainer feature writes the trainer's unit.
if [ "$build" = 1 ]; then
  cargo build --locked --profile "$profile" -p fastrlap-trainer -p fastrlap --bins
else
  for b in fastrlap fastrlap-trainer; do
    [ -x "$out/$b" ] || { echo "build-trainer: --no-build, but $out/$b is not built" >&2; exit 1; }
  done
fi

# What the package installs besides the binary, where cargo-deb looks for it
# (target/release/fastrlap-trainer-package/ in trainer/Cargo.toml's assets).
stage="$out/fastrlap-trainer-package"
rm -rf "$stage"
mkdir -p "$stage/all-units" "$stage/units" "$stage/etc" "$stage/models"
"$out/fastrlap" deploy systemd --out "$stage/all-units" >/dev/null
mv "$stage/all-units/fastrlap-trainer@.service" "$stage/units/"
rm -r "$stage/all-units"
cp models/encoder.onnx "$stage/models/encoder.onnx"
# The shipped config with the package's paths: the keys and the cars' data in the state
# folder, the encoder the package holds, and ONNX Runtime where docs/car.md says to put it.
keys=/var/lib/fastrlap-trainer/keys
sed -e 's|^library = "[^"]*"\(.*\)$|library = "/usr/local/lib/libonnxruntime.so"   # the onnxruntime wheel'"'"'s library: link it here|' \
  -e 's|^model = "../models/encoder.onnx"|model = "/usr/share/fastrlap-trainer/models/encoder.onnx"|' \
  -e 's|^signing_key = "[^"]*"|signing_key = "'$keys'/actor.key"|' \
  -e 's|^data_dir = "[^"]*"|data_dir = "/var/lib/fastrlap-trainer/data"|' \
  -e 's|^# tls = { root_ca = "../var/keys/ca.crt", cert = "../var/keys/trainer.crt", key = "../var/keys/trainer.key" }|# tls = { root_ca = "'$keys'/ca.crt", cert = "'$keys'/trainer.crt", key = "'$keys'/trainer.key" }|' \
  config/fastrlap.toml > "$stage/etc/trainer.toml"
for key in 'library = "/usr/local/lib/' 'model = "/usr/share/' "signing_key = \"$keys/" \
  'data_dir = "/var/lib/' "# tls = { root_ca = \"$keys/"; do
  grep -q "^$key" "$stage/etc/trainer.toml" ||
    { echo "build-trainer: config/fastrlap.toml changed: cannot set $key for the package" >&2; exit 1; }
done

cargo deb --no-build --locked -p fastrlap-trainer --profile "$profile" \
  --output "${CARGO_TARGET_DIR:-target}/debian/"
