#!/usr/bin/env bash
# Builds LatentDrive's two images from this machine alone:
#   latentdrive:latest            every role (replay, learner, actor, monitor, train)
#   latentdrive-zenohd:<zenoh>    zenohd with the REST plugin beside it
# The base image comes from docker/base.sh (debootstrap) when it cannot be pulled; the binaries
# are built on the host with the project's cargo cache and copied in. Run from anywhere.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/latentdrive/target}"
ZENOH_VERSION="$(awk '/^name = "zenoh"$/{getline; gsub(/[^0-9.]/,""); print; exit}' Cargo.lock)"

docker/base.sh
echo "build: latentdrive binary"
cargo build --release --locked --bin latentdrive
mkdir -p docker/bin
install -m 0755 "$CARGO_TARGET_DIR/release/latentdrive" docker/bin/latentdrive
if [ ! -x docker/bin/zenohd ] || [ ! -f docker/bin/libzenoh_plugin_rest.so ] \
   || [[ "$(docker/bin/zenohd --version 2>/dev/null || true)" != *"v$ZENOH_VERSION"* ]]; then
  docker/zenohd/build.sh
fi
echo "build: images"
docker build -q -f docker/Dockerfile -t latentdrive:latest . >/dev/null
docker build -q -f docker/zenohd/Dockerfile -t "latentdrive-zenohd:$ZENOH_VERSION" . >/dev/null
docker image ls --format '  {{.Repository}}:{{.Tag}}  {{.Size}}' | grep -E '^  latentdrive' || true
