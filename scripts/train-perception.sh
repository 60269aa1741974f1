#!/usr/bin/env bash
# Reproduces the shipped encoder models/encoder-default: records the data set (seed 1) and a
# test set (seed 2), trains with the shipped recipe (config/encoder-default.toml: the default
# preset and seed, 3000 steps, no augmentation), evaluates it, and copies the model into
# models/encoder-default. Takes about half an hour on 2 cores.
#   scripts/train-perception.sh [OUT_DIR] [CONFIG]   (defaults: runs/perception,
#   config/encoder-default.toml; config/default.toml trains the augmented 6000-step recipe)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --release --locked --bin latentdrive
bin="$CARGO_TARGET_DIR/release/latentdrive"
out="${1:-runs/perception}"
config="${2:-config/encoder-default.toml}"
mkdir -p "$out"
"$bin" collect --seed 1 --out "$out/train.mcap"
"$bin" collect --seed 2 --episodes 300 --out "$out/test.mcap"
"$bin" --config "$config" perception train --data "$out/train.mcap" --out "$out/model" --resume
"$bin" perception eval --model "$out/model" --data "$out/test.mcap" --json | tee "$out/eval.json"
mkdir -p models/encoder-default
cp "$out/model/"{encoder.safetensors,model.safetensors,manifest.json,metrics.csv,grid.png,config.toml} models/encoder-default/
cp "$out/eval.json" models/encoder-default/eval.json
echo "models/encoder-default updated"
