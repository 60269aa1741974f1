#!/usr/bin/env bash
# Reproduces a shipped encoder: records the data set (seed 1) and a test set (seed 2), trains
# with a recipe, evaluates it on the test set, and copies the model into a models/ folder.
#   scripts/train-perception.sh [OUT_DIR] [CONFIG] [INIT] [DEST]
# CEILING=DIR (a label autoencoder's model folder) adds its IoU to the evaluation; BIN=PATH
# uses that binary instead of building one.
# Defaults: runs/perception, config/encoder-default.toml (the default preset and seed, 3000
# steps, no augmentation: models/encoder-default, about half an hour on 2 cores), no INIT
# (random initialization), DEST models/encoder-default. INIT is a trained model folder to
# fine-tune from. models/encoder-augmented is
#   scripts/train-perception.sh runs/encoder-augmented config/encoder-augmented.toml \
#     models/encoder-default models/encoder-augmented
# (about 20 min). Every model folder gets the decoder too (model.safetensors), so that
# `perception eval` works on it. DATA=DIR keeps the data sets in DIR instead of OUT_DIR, so that
# several recipes (an RGB encoder and the label autoencoder, config/encoder-ceiling.toml)
# train and test on the same frames. The data set is recorded with CONFIG's [collect].
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
# BIN=PATH runs that binary instead of building one (a long training keeps its own copy while
# the checkout changes).
if [[ -n "${BIN:-}" ]]; then
  bin="$BIN"
else
  cargo build --release --locked --bin latentdrive
  bin="$CARGO_TARGET_DIR/release/latentdrive"
fi
out="${1:-runs/perception}"
config="${2:-config/encoder-default.toml}"
init="${3:-}"
dest="${4:-models/encoder-default}"
data="${DATA:-$out}"
mkdir -p "$out" "$data"
# Data sets already recorded are kept (written under another name first, so a killed
# recording is never taken for a finished one).
if [[ ! -f "$data/train.mcap" ]]; then
  "$bin" --config "$config" collect --seed 1 --out "$data/train.partial.mcap"
  mv "$data/train.partial.mcap" "$data/train.mcap"
fi
if [[ ! -f "$data/test.mcap" ]]; then
  "$bin" --config "$config" collect --seed 2 --episodes 300 --out "$data/test.partial.mcap"
  mv "$data/test.partial.mcap" "$data/test.mcap"
fi
init_args=()
[[ -n "$init" ]] && init_args=(--init "$init")
"$bin" --config "$config" perception train --data "$data/train.mcap" --out "$out/model" --resume "${init_args[@]}"
ceiling_args=()
[[ -n "${CEILING:-}" ]] && ceiling_args=(--ceiling "$CEILING")
"$bin" perception eval --model "$out/model" --data "$data/test.mcap" "${ceiling_args[@]}" \
  --grids "$out/grids" --json > "$out/eval.json"
"$bin" perception eval --model "$out/model" --data "$data/test.mcap" "${ceiling_args[@]}" \
  > "$out/eval.md"
cat "$out/eval.md"
mkdir -p "$dest"
cp "$out/model/"{encoder.safetensors,model.safetensors,manifest.json,metrics.csv,grid.png,config.toml} "$dest/"
cp "$out/eval.json" "$out/eval.md" "$dest/"
mkdir -p "$dest/grids" && cp "$out/grids/"*.png "$dest/grids/"
echo "$dest updated"
