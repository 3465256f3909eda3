#!/usr/bin/env bash
# Installs the onboard set on a car (or into a staging folder with --destdir):
#   PREFIX/bin/            fastrlap and the onboard services (built by scripts/build-car.sh)
#   PREFIX/lib/            the ONNX Runtime library (--ort-library; default .ort's)
#   PREFIX/share/fastrlap/ the encoder, an untrained initial actor
#   CONFIG_DIR/fastrlap.toml   a config for this layout (never overwritten)
#   UNIT_DIR/              the systemd units (fastrlap deploy systemd)
#   /usr/lib/sysusers.d/fastrlap.conf   the `fastrlap` user the services run as
# Then, on the car: systemd-sysusers && systemctl daemon-reload &&
# systemctl enable --now fastrlap@CAR.target
set -euo pipefail
cd "$(dirname "$0")/.."

prefix=/opt/fastrlap
destdir=
car=car
config_dir=/etc/fastrlap
unit_dir=/etc/systemd/system
bin_dir=target/release
ort_library=".ort/libonnxruntime.so.1.31.1"

usage() {
  cat <<USAGE
usage: scripts/install-car.sh [--prefix P] [--destdir D] [--car NAME] [--config-dir DIR]
                              [--unit-dir DIR] [--bin-dir DIR] [--ort-library FILE]
  --prefix P        install root of binaries, library and models [$prefix]
  --destdir D       stage everything below D (D/P/..., D/etc/...) instead of the live system
  --car NAME        the car's name in the config and units [$car]
  --config-dir DIR  where the config goes [$config_dir]
  --unit-dir DIR    where the units go [$unit_dir]
  --bin-dir DIR     where the built binaries are [$bin_dir]
  --ort-library F   the ONNX Runtime library to install, e.g. JetPack's
                    /usr/lib/aarch64-linux-gnu/libonnxruntime.so.1.20.1 [$ort_library]
USAGE
}

while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) prefix="$2"; shift 2 ;;
    --destdir) destdir="$2"; shift 2 ;;
    --car) car="$2"; shift 2 ;;
    --config-dir) config_dir="$2"; shift 2 ;;
    --unit-dir) unit_dir="$2"; shift 2 ;;
    --bin-dir) bin_dir="$2"; shift 2 ;;
    --ort-library) ort_library="$2"; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "install-car: unknown argument $1" >&2; usage >&2; exit 2 ;;
  esac
done

binaries=(fastrlap fastrlap-sensors fastrlap-encoder fastrlap-controller fastrlap-uplink fastrlap-recorder fastrlap-bridge)
for b in "${binaries[@]}"; do
  if [ ! -x "$bin_dir/$b" ]; then
    echo "install-car: $bin_dir/$b is missing: run scripts/build-car.sh first (or pass --bin-dir)" >&2
    exit 1
  fi
done
if [ ! -f "$ort_library" ]; then
  echo "install-car: no ONNX Runtime library at $ort_library (scripts/setup.sh, or --ort-library)" >&2
  exit 1
fi

root="$destdir$prefix"
ort_name="$(basename "$ort_library")"
install -d "$root/bin" "$root/lib" "$root/share/fastrlap/models"
for b in "${binaries[@]}"; do
  install -m 0755 "$bin_dir/$b" "$root/bin/$b"
done
install -m 0644 "$ort_library" "$root/lib/$ort_name"
install -m 0644 models/encoder.onnx "$root/share/fastrlap/models/encoder.onnx"
"$bin_dir/fastrlap" model random-actor --seed 0 \
  --out "$root/share/fastrlap/models/actor-initial.onnx" >/dev/null

config="$destdir$config_dir/fastrlap.toml"
install -d "$destdir$config_dir"
if [ -e "$config" ]; then
  echo "install-car: keeping the existing $config" >&2
else
  {
    echo "# Written by scripts/install-car.sh for the layout under $prefix."
    echo "# Relative paths are relative to this file's folder."
    echo
    # The car example of the shipped config, uncommented, under this car's name.
    sed -n '/^# \[cars\.car\]/,/^# (end of the car example)/p' config/fastrlap.toml \
      | sed -e '/^# (end of the car example)/d' -e 's/^# //' -e '/^#/d' \
      | sed -e "s/^\[cars\.car\]/[cars.$car]/" -e "s/^\[cars\.car\./[cars.$car./"
    cat <<TOML

[onnxruntime]
library = "$prefix/lib/$ort_name"   # or JetPack's; ORT_DYLIB_PATH in the units otherwise
execution_providers = ["cpu"]       # on a Jetson: ["tensorrt", "cuda", "cpu"]

[encoder]
model = "$prefix/share/fastrlap/models/encoder.onnx"

[uplink]
spool_dir = "/var/lib/fastrlap/spool"
models_dir = "/var/lib/fastrlap/models"
public_key = "actor.pub"            # the trainer's key: copy it to $config_dir/actor.pub

[uplink.zenoh]
connect = ["tcp/127.0.0.1:7447"]    # the trainer over mutual TLS, e.g. "tls/192.168.1.10:7447", with
# tls = { root_ca = "ca.crt", cert = "$car.crt", key = "$car.key" }  # fastrlap-trainer enroll --car $car

# [realtime.sensors]               # optional, per service; see the README
# cpu_affinity = [3]
# sched_fifo = 50
# mlockall = true
TOML
  } > "$config.partial"
  mv "$config.partial" "$config"
fi

"$bin_dir/fastrlap" deploy systemd --car "$car" --out "$destdir$unit_dir" \
  --prefix "$prefix" --config "$config_dir/fastrlap.toml" \
  --ort-library "$prefix/lib/$ort_name" >/dev/null

install -d "$destdir/usr/lib/sysusers.d"
cat > "$destdir/usr/lib/sysusers.d/fastrlap.conf" <<'SYSUSERS'
# The user the onboard services run as (systemd-sysusers creates it).
u fastrlap - "fastrlap onboard services" /var/lib/fastrlap
SYSUSERS

echo "install-car: installed under ${destdir:-/}: $prefix, $config_dir/fastrlap.toml, $unit_dir"
if [ -z "$destdir" ]; then
  echo "next: systemd-sysusers && systemctl daemon-reload && systemctl enable --now fastrlap@$car.target"
fi
