#!/usr/bin/env bash
# Builds exactly the onboard set, natively, on the car's computer (a Jetson): the six
# services and `fastrlap` without the trainer (no candle). Nothing here cross-compiles.
#
# On JetPack (Ubuntu, aarch64), once:
#   curl https://sh.rustup.rs -sSf | sh        # Rust (rust-version in Cargo.toml or newer)
#   sudo apt-get install build-essential pkg-config
#   NVIDIA's ONNX Runtime with CUDA/TensorRT: the onnxruntime-gpu wheel for your JetPack
#   from NVIDIA's Jetson Zoo carries onnxruntime/capi/libonnxruntime.so.1.x (1.17 or newer);
#   pass that file to scripts/install-car.sh --ort-library.
# Then: scripts/build-car.sh && sudo scripts/install-car.sh --car NAME --ort-library FILE
set -euo pipefail
cd "$(dirname "$0")/.."
services=(-p fastrlap-sensors -p fastrlap-encoder -p fastrlap-controller -p fastrlap-uplink -p fastrlap-recorder -p fastrlap-bridge)
cargo build --release --locked "${services[@]}" --bins
cargo build --release --locked -p fastrlap --no-default-features --bin fastrlap
echo "build-car: onboard set in ${CARGO_TARGET_DIR:-target}/release" >&2
