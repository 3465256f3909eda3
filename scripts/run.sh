#!/usr/bin/env bash
# The main job: build everything, then the whole system practises on a shipped track in
# simulation: every service a process of its own, the slow demo lap, checkpoints, the
# trainer, and autonomous practice with a live view of the lap times.
# Usage: scripts/run.sh [TRACK [MINUTES]]   (default: tracks/indoor-c.toml, 20 simulated
# minutes); results land in out/<track>/ (an earlier run there is moved aside). One update
# every second step (--utd 4): half the wall time of fastrlap practice's defaults.
set -euo pipefail
cd "$(dirname "$0")/.."
track="${1:-tracks/indoor-c.toml}"
minutes="${2:-20}"
name="$(basename "$track" .toml)"
out="out/$name"

scripts/setup.sh
cargo build --release --workspace
bin=target/release/fastrlap

"$bin" check-track "$track"
if [ -e "$out" ]; then
    mv "$out" "$out.$(date +%Y%m%d-%H%M%S)"
fi
"$bin" practice --track "$track" --minutes "$minutes" --utd 4 --out "$out"
echo "== results in $out/: metrics.json, laps.png (lap times), paths.png (paths driven),"
echo "   practice.mcap and demo.mcap (open in Foxglove), logs/ (each service's log)"
