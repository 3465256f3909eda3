#!/usr/bin/env bash
# Installs what the project needs besides Rust, inside the project only:
#   .venv/  a Python environment with onnxruntime 1.31.1 (the parity tests compare with it)
#           and eclipse-zenoh 1.10.2 (an independent zenoh client for the TLS tests)
#   .ort/   libonnxruntime.so.1.31.1 taken from that wheel, which the services load, and
#           libonnxruntime.so.1.20.1 from the 1.20.1 wheel (the oldest release the services
#           support: JetPack's builds are of that age; a test runs the loop on it)
# and, from Debian's packages, the HDF5 library the RECON importer links (libhdf5-dev) and
# GStreamer's development files and plugins (the sensors service's GStreamer camera source,
# its tests' test pattern, JPEG decoder and v4l2src).
# Safe to run again: it does nothing when all are in place.
set -euo pipefail
cd "$(dirname "$0")/.."
ORT_VERSION=1.31.1
ORT_OLDEST=1.20.1
ZENOH_VERSION=1.10.2
lib=".ort/libonnxruntime.so.$ORT_VERSION"
oldest=".ort/libonnxruntime.so.$ORT_OLDEST"

have_venv() { [ -x .venv/bin/python ] && .venv/bin/python -c "import onnxruntime, numpy" 2>/dev/null; }
have_zenoh() { [ -x .venv/bin/python ] && .venv/bin/python -c "import zenoh" 2>/dev/null; }
have_hdf5() { command -v pkg-config >/dev/null 2>&1 && pkg-config --exists hdf5; }

have_systemd_analyze() { command -v systemd-analyze >/dev/null 2>&1; }
GST_PACKAGES="libgstreamer1.0-dev libgstreamer-plugins-base1.0-dev gstreamer1.0-plugins-base gstreamer1.0-plugins-good gstreamer1.0-tools"
have_gstreamer() {
  command -v pkg-config >/dev/null 2>&1 && pkg-config --exists gstreamer-1.0 gstreamer-app-1.0 gstreamer-video-1.0 &&
    command -v gst-inspect-1.0 >/dev/null 2>&1 &&
    for element in videotestsrc videoconvert appsink jpegdec v4l2src; do
      gst-inspect-1.0 --exists "$element" || return 1
    done
}

if [ -f "$lib" ] && [ -f "$oldest" ] && have_venv && have_zenoh && have_hdf5 && have_systemd_analyze && have_gstreamer; then
  exit 0
fi

if ! have_hdf5; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing libhdf5-dev and pkg-config with apt-get (the RECON importer)" >&2
    apt-get update -qq && apt-get install -y -qq --no-install-recommends libhdf5-dev pkg-config >/dev/null
  else
    echo "setup: needs the HDF5 library (on Debian: sudo apt-get install libhdf5-dev pkg-config)" >&2
    exit 1
  fi
fi

if ! have_systemd_analyze; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing systemd with apt-get (systemd-analyze checks the units)" >&2
    apt-get update -qq && apt-get install -y -qq --no-install-recommends systemd >/dev/null
  else
    echo "setup: needs systemd-analyze (on Debian: sudo apt-get install systemd)" >&2
    exit 1
  fi
fi

if ! have_gstreamer; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing GStreamer with apt-get (the GStreamer camera source)" >&2
    # shellcheck disable=SC2086
    apt-get update -qq && apt-get install -y -qq --no-install-recommends $GST_PACKAGES pkg-config >/dev/null
  else
    echo "setup: needs GStreamer (on Debian: sudo apt-get install $GST_PACKAGES)," >&2
    exit 1
  fi
fi

if ! command -v python3 >/dev/null 2>&1 || ! python3 -c "import venv, ensurepip" 2>/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing python3 and python3-venv with apt-get" >&2
    apt-get update -qq && apt-get install -y -qq python3 python3-venv >/dev/null
  else
    echo "setup: needs python3 with venv (on Debian: sudo apt-get install python3 python3-venv)" >&2
    exit 1
  fi
fi

if ! have_venv; then
  echo "setup: creating .venv with onnxruntime==$ORT_VERSION" >&2
  rm -rf .venv
  python3 -m venv .venv
  .venv/bin/python -m pip install --quiet --disable-pip-version-check "onnxruntime==$ORT_VERSION"
fi

if ! have_zenoh; then
  echo "setup: installing eclipse-zenoh==$ZENOH_VERSION into .venv" >&2
  .venv/bin/python -m pip install --quiet --disable-pip-version-check "eclipse-zenoh==$ZENOH_VERSION"
fi

if [ ! -f "$lib" ]; then
  src="$(.venv/bin/python -c 'import onnxruntime, os; print(os.path.join(os.path.dirname(onnxruntime.__file__), "capi"))')/libonnxruntime.so.$ORT_VERSION"
  if [ ! -f "$src" ]; then
    echo "setup: the onnxruntime wheel has no $src" >&2
    exit 1
  fi
  mkdir -p .ort
  cp "$src" "$lib.partial"
  mv "$lib.partial" "$lib"
  echo "setup: ONNX Runtime $ORT_VERSION in $lib" >&2
fi

if [ ! -f "$oldest" ]; then
  echo "setup: fetching the onnxruntime==$ORT_OLDEST wheel for its library" >&2
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  .venv/bin/python -m pip download --quiet --disable-pip-version-check --no-deps \
    --only-binary=:all: -d "$tmp" "onnxruntime==$ORT_OLDEST"
  .venv/bin/python - "$tmp" "$ORT_OLDEST" "$oldest.partial" <<'PY'
import glob, sys, zipfile
folder, version, out = sys.argv[1:]
wheel = glob.glob(f"{folder}/onnxruntime-{version}-*.whl")[0]
with zipfile.ZipFile(wheel) as z, open(out, "wb") as f:
    f.write(z.read(f"onnxruntime/capi/libonnxruntime.so.{version}"))
PY
  mv "$oldest.partial" "$oldest"
  echo "setup: ONNX Runtime $ORT_OLDEST in $oldest" >&2
fi
