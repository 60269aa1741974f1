#!/usr/bin/env bash
# Runs every test on a fresh machine: installs what is missing, then the whole workspace's
# tests in the release profile (one profile for building, testing and running).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo test --release --locked --workspace --all-targets "$@"
