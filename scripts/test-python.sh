#!/usr/bin/env bash
# The Python package's tests: a virtual environment (~/.cache/latentdrive/venv) with maturin,
# Gymnasium, NumPy and pytest from PyPI, the package built from python/ into it (maturin, the
# workspace's target folder, so nothing is built twice), then pytest on python/tests.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/latentdrive/target}"
venv="${LATENTDRIVE_VENV:-$HOME/.cache/latentdrive/venv}"
if [ ! -x "$venv/bin/python" ]; then
  echo "python: creating $venv"
  python3 -m venv "$venv"
fi
export PATH="$venv/bin:$PATH"
"$venv/bin/python" -m pip install -q "maturin>=1.7,<2" "gymnasium>=1.0" "numpy>=1.24" "pytest>=7"
echo "== python: building the package (maturin)"
"$venv/bin/python" -m pip install -q --no-build-isolation ./python
echo "== python: pytest"
"$venv/bin/python" -m pytest -q python/tests "$@"
