#!/usr/bin/env bash
# Runs every test on a fresh machine: installs what is missing, then the whole workspace's
# tests in the release profile (one profile for building, testing and running), the Python
# package's tests (scripts/test-python.sh), a short fuzz run of every decoder (scripts/fuzz.sh), then the docker compose system test
# (docker/test.sh: builds the images, brings the stack up with 4 actors, checks it, tears it
# down).
#
# Without a Docker engine the compose test is skipped with a message, unless
# LATENTDRIVE_REQUIRE_DOCKER=1 (CI sets it, so CI cannot skip it); LATENTDRIVE_SKIP_DOCKER=1
# skips it on purpose. Extra arguments go to `cargo test`.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
# Mesa's Vulkan loader wants a runtime folder; the binary makes one itself, tests that render in
# their own process get this one.
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then
  XDG_RUNTIME_DIR="$(mktemp -d)"
  export XDG_RUNTIME_DIR
fi
# Each phase says when it starts and how long the last one took, so that a CI log shows where
# the minutes go.
t0=$(date +%s); tp=$t0
phase() {
  local now; now=$(date +%s)
  echo "== $1 (at $(( now - t0 )) s; the previous phase took $(( now - tp )) s)"
  tp=$now
}
# maturin (scripts/test-python.sh) and docker/build.sh build one package alone: it must reuse this
# build's crates, not compile them again.
phase "feature check (scripts/same-features.sh)"
scripts/same-features.sh latentdrive
scripts/same-features.sh latentdrive-python extension-module
phase "cargo test"
# tests/two_routers.rs and tests/tls.rs need root for their network namespaces; without root they fail unless
# skipped on purpose, which this script does, and says so (CI runs as root and may not skip).
if [ "$(id -u)" -ne 0 ] && [ "${LATENTDRIVE_REQUIRE_NETNS:-0}" != 1 ]; then
  echo "test: not root, so tests/two_routers.rs and tests/tls.rs are skipped (LATENTDRIVE_SKIP_NETNS=1)"
  export LATENTDRIVE_SKIP_NETNS=1
fi
cargo test --release --locked --workspace --all-targets "$@"

# The Python package (python/): built with maturin into a virtual environment, then pytest.
phase "python package (scripts/test-python.sh)"
scripts/test-python.sh

# Every decoder under AFL++ for 10 s (installs cargo-afl the first time, a few minutes);
# LATENTDRIVE_SKIP_FUZZ=1 skips it on purpose.
if [ "${LATENTDRIVE_SKIP_FUZZ:-0}" = 1 ]; then
  echo "test: fuzz run skipped (LATENTDRIVE_SKIP_FUZZ=1)"
else
  phase "fuzz run (scripts/fuzz.sh --seconds 10)"
  scripts/fuzz.sh --seconds 10
fi

if [ "${LATENTDRIVE_SKIP_DOCKER:-0}" = 1 ]; then
  echo "test: compose test skipped (LATENTDRIVE_SKIP_DOCKER=1)"
elif docker info >/dev/null 2>&1; then
  phase "compose system test (docker/test.sh)"
  docker/test.sh
elif [ "${LATENTDRIVE_REQUIRE_DOCKER:-0}" = 1 ]; then
  echo "test: no Docker engine, and LATENTDRIVE_REQUIRE_DOCKER=1" >&2
  exit 1
else
  echo "test: no Docker engine here: compose test skipped"
fi
phase "done"
