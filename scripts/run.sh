#!/usr/bin/env bash
# The main job on a fresh machine: installs what is missing, builds, then trains LatentDrive's
# general driver (config/general.toml: one policy for every track family; replay service,
# learner and an actor over an embedded zenoh router, the shipped encoder, a live progress
# line, run folder runs/general/) and evaluates the final policy greedily on each family.
# Extra arguments go to `latentdrive train`; `--config config/default.toml` trains the paper's
# setting instead (or set LATENTDRIVE_CONFIG).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --release --locked --bin latentdrive
export LATENTDRIVE_CONFIG="${LATENTDRIVE_CONFIG:-config/general.toml}"
exec "$CARGO_TARGET_DIR/release/latentdrive" train --eval-episodes 30 "$@"
