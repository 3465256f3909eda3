#!/usr/bin/env bash
# The main job: build everything and drive the simulated car on a shipped track.
# Usage: scripts/run.sh [TRACK]   (default: tracks/indoor-c.toml); results land in out/.
set -euo pipefail
cd "$(dirname "$0")/.."
track="${1:-tracks/indoor-c.toml}"
name="$(basename "$track" .toml)"
out="out/$name"
mkdir -p "$out"

scripts/setup.sh
cargo build --release --workspace
bin=target/release/fastrlap

"$bin" check-track "$track"
echo "== slow demo lap through the onboard services (sensors and recorder as processes)"
"$bin" demo --track "$track" --out "$out"
echo "== privileged expert (the reference lap time learned driving is compared against)"
"$bin" drive --track "$track" --driver expert --laps 3 --trajectory "$out/expert.csv"
"$bin" map --track "$track" --trajectory "$out/expert.csv" --out "$out/map.png"
"$bin" render --track "$track" --scale 4 --out "$out/camera.png"
echo "== results in $out/: demo.mcap (open in Foxglove), demo.json, map.png (top-down, expert"
echo "   path in red), camera.png (first-person view)"
