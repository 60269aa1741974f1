#!/usr/bin/env bash
# Installs what a fresh machine lacks to build and run LatentDrive: Mesa's software Vulkan
# (so the camera renders without a GPU) and a Rust toolchain check. Safe to run again.
set -euo pipefail

need_pkgs=()
# The Vulkan loader and Mesa's software driver (lavapipe): loaded at run time by wgpu.
dpkg -s libvulkan1 >/dev/null 2>&1 || need_pkgs+=(libvulkan1)
dpkg -s mesa-vulkan-drivers >/dev/null 2>&1 || need_pkgs+=(mesa-vulkan-drivers)
# The system tests: network namespaces (ip), and REST checks of the compose stack (curl).
command -v ip >/dev/null 2>&1 || need_pkgs+=(iproute2)
command -v curl >/dev/null 2>&1 || need_pkgs+=(curl)
# The compose test reads the router's JSON answers with python3; the Python package's tests
# run in a virtual environment (python3 -m venv, which Debian ships apart).
command -v python3 >/dev/null 2>&1 || need_pkgs+=(python3)
dpkg -s python3-venv >/dev/null 2>&1 || need_pkgs+=(python3-venv)
# The certificates of TLS links (scripts/make-certs.sh, and the test that uses it).
command -v openssl >/dev/null 2>&1 || need_pkgs+=(openssl)

if [ ${#need_pkgs[@]} -gt 0 ]; then
  echo "setup: installing ${need_pkgs[*]}"
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq || true
  $SUDO apt-get install -y -qq "${need_pkgs[@]}"
fi

if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: cargo not found; install Rust (https://rustup.rs) and run again" >&2
  exit 1
fi

# One target folder outside the checkout, so that repeated runs (and CI) build incrementally.
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/latentdrive/target}"
