#!/usr/bin/env bash
# Checks that a package built alone (maturin builds `latentdrive-python` so, docker/build.sh
# the `latentdrive` binary) gives every dependency the features that the workspace's test build
# (scripts/test.sh) gives it. Where one differs, that crate and every crate above it are compiled
# a second time: 7–15 min on 2 cores. Prints the crates that differ and exits 1.
#
#   scripts/same-features.sh PACKAGE [FEATURE...]
#
# A crate can be built twice in one build, for the target and for the host (build scripts and
# proc-macros) with other features, so the crates built for the target are compared alone
# (`no-proc-macro`, no build edges), then every crate.
set -euo pipefail
cd "$(dirname "$0")/.."
package="${1:?usage: scripts/same-features.sh PACKAGE [FEATURE...]}"
shift
features=()
[ $# -eq 0 ] || features=(--features "$*")
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
# Each tree goes to a file first, so that a failing `cargo tree` stops the check.
tree() { local out="$1"; shift; cargo tree --quiet --locked -f '{p} [{f}]' --prefix none "$@" >"$tmp/raw"; sort -u "$tmp/raw" >"$tmp/$out"; }
tree alone-target -p "$package" "${features[@]}" -e normal,no-proc-macro
tree workspace-target --workspace -e normal,dev,no-proc-macro
tree alone-all -p "$package" "${features[@]}" -e normal,build
tree workspace-all --workspace -e normal,build,dev
differ="$( { comm -23 "$tmp/alone-target" "$tmp/workspace-target"; comm -23 "$tmp/alone-all" "$tmp/workspace-all"; } \
  | grep -v -e '(\*)$' -e "^$package " -e '^pyo3' | sort -u || true)"
if [ -n "$differ" ]; then
  echo "same-features: $package built alone gives these dependencies other features than the" >&2
  echo "workspace's test build, so they would be compiled twice; unify them in its Cargo.toml:" >&2
  echo "$differ" >&2
  exit 1
fi
