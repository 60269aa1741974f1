#!/usr/bin/env bash
# Builds zenohd and its REST plugin (libzenoh_plugin_rest.so) from crates.io, at the zenoh
# version the project uses, with this machine's rustc, into docker/bin/.
#
# zenohd from crates.io does not carry the REST plugin built in, and a dynamic plugin is only
# loaded when it was built with the same rustc, the same zenoh version and the same zenoh
# features as the router. So both are built here in one cargo workspace (one feature set, one
# Cargo.lock: docker/zenohd/Cargo.lock), with only the transports the deployment uses.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
ZENOH_VERSION="$(awk '/^name = "zenoh"$/{getline; gsub(/[^0-9.]/,""); print; exit}' "$repo/Cargo.lock")"
cache="${LATENTDRIVE_CACHE:-$HOME/.cache/latentdrive}"
work="$cache/zenohd-$ZENOH_VERSION"
out="$repo/docker/bin"
mkdir -p "$work" "$out"

for crate in zenohd zenoh-plugin-rest; do
  if [ ! -f "$work/$crate/Cargo.toml" ]; then
    echo "zenohd: fetching $crate $ZENOH_VERSION from crates.io"
    tmp="$(mktemp -d)"
    curl -sSfL "https://static.crates.io/crates/$crate/$crate-$ZENOH_VERSION.crate" | tar -xz -C "$tmp"
    rm -rf "$work/$crate"
    mv "$tmp/$crate-$ZENOH_VERSION" "$work/$crate"
    rm -rf "$tmp"
  fi
done

cat > "$work/Cargo.toml" <<TOML
[workspace]
members = ["zenohd", "zenoh-plugin-rest"]
resolver = "2"

[profile.release]
debug = false
TOML
if [ -f "$here/Cargo.lock" ]; then cp "$here/Cargo.lock" "$work/Cargo.lock"; fi

export CARGO_TARGET_DIR="$cache/zenohd-target"
(
  cd "$work"
  cargo build --release -p zenohd -p zenoh-plugin-rest --no-default-features \
    --features "zenoh/transport_tcp,zenoh/auth_usrpwd,zenoh-plugin-rest/dynamic_plugin"
)
# Keep the resolved versions with the repo, so the next build resolves the same.
cp "$work/Cargo.lock" "$here/Cargo.lock"
install -m 0755 "$CARGO_TARGET_DIR/release/zenohd" "$out/zenohd"
install -m 0644 "$CARGO_TARGET_DIR/release/libzenoh_plugin_rest.so" "$out/libzenoh_plugin_rest.so"
version="$("$out/zenohd" --version 2>&1 || true)"
echo "zenohd: ${version%%$'\n'*} and libzenoh_plugin_rest.so in $out"
