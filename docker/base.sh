#!/usr/bin/env bash
# Makes the base image the Dockerfiles name, `debian:bookworm-slim`, on a machine whose Docker
# engine cannot pull: a minimal Debian root file system made with debootstrap from Debian's
# package mirror, loaded with `docker import`. Does nothing when the image is already there
# (on a machine with a registry, `docker pull debian:bookworm-slim` does the same job).
set -euo pipefail
BASE="${LATENTDRIVE_BASE_IMAGE:-debian:bookworm-slim}"
MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"

if docker image inspect "$BASE" >/dev/null 2>&1; then
  echo "base: $BASE present"
  exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
if ! command -v debootstrap >/dev/null 2>&1; then
  echo "base: installing debootstrap"
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap
fi
root="$(mktemp -d /var/tmp/latentdrive-rootfs.XXXXXX)"
trap '$SUDO rm -rf "$root"' EXIT
echo "base: debootstrap bookworm (minbase) into $root"
$SUDO debootstrap --variant=minbase --include=ca-certificates bookworm "$root" "$MIRROR" >/dev/null
$SUDO rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
$SUDO tar -C "$root" -c . | docker import -c 'CMD ["bash"]' - "$BASE" >/dev/null
echo "base: $BASE imported ($(docker image inspect -f '{{.Size}}' "$BASE" | awk '{printf "%.0f MB", $1/1e6}'))"
