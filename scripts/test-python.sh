#!/usr/bin/env bash
# The Python package's tests: a virtual environment (~/.cache/latentdrive/venv) with maturin,
# Gymnasium, NumPy, pytest and PyTorch from PyPI (PyPI's torch comes with CUDA's libraries:
# about 3 GB to fetch and 1.5 min to install, once), the package built from python/ into it
# (maturin, the workspace's target folder, so nothing is built twice), then pytest on
# python/tests. The policy tests compare with the `latentdrive` binary, built here if missing.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/latentdrive/target}"
venv="${LATENTDRIVE_VENV:-$HOME/.cache/latentdrive/venv}"
# A venv without pip (its creation cut short) is made again.
if ! "$venv/bin/python" -m pip --version >/dev/null 2>&1; then
  echo "python: creating $venv"
  python3 -m venv --clear "$venv"
fi
export PATH="$venv/bin:$PATH"
"$venv/bin/python" -m pip install -q "maturin>=1.7,<2" "gymnasium>=1.0" "numpy>=1.24" "pytest>=7" "torch>=2"
# The binary as `cargo test --workspace` (scripts/test.sh) builds it: the same command with
# --no-run is a no-op when that build is current and rebuilds what changed otherwise (a build
# of the binary alone would resolve other features and rebuild shared crates).
export LATENTDRIVE_BIN="$CARGO_TARGET_DIR/release/latentdrive"
cargo test --release --locked --workspace --all-targets --no-run --quiet
# maturin builds the package alone; its dependencies must carry the features the workspace
# build gave them, or the whole tree compiles a second time (python/Cargo.toml says how).
scripts/same-features.sh latentdrive-python extension-module
echo "== python: building the package (maturin)"
"$venv/bin/python" -m pip install -q --no-build-isolation ./python
echo "== python: pytest"
"$venv/bin/python" -m pytest -q python/tests "$@"
