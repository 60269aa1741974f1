#!/usr/bin/env bash
# The main job on a fresh machine: installs what is missing, builds, and runs LatentDrive with
# its default configuration, showing progress. Extra arguments go to the command.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --release --locked --bin latentdrive
exec "$CARGO_TARGET_DIR/release/latentdrive" demo "$@"
