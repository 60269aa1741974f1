#!/usr/bin/env bash
# The main job on a fresh machine: installs what is missing, builds, then trains LatentDrive
# with its default configuration (replay service, learner and an actor over an embedded zenoh
# router, the shipped encoder, a live progress line, run folder runs/default/) and evaluates
# the final policy greedily. Extra arguments go to `latentdrive train`.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --release --locked --bin latentdrive
exec "$CARGO_TARGET_DIR/release/latentdrive" train --eval-episodes 100 "$@"
