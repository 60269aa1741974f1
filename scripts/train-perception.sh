#!/usr/bin/env bash
# Reproduces the shipped encoder models/encoder-default: records the data set (seed 1) and a
# test set (seed 2), trains the default preset with the default seed, evaluates it, and copies
# the model into models/encoder-default. Takes about an hour on 2 cores.
#   scripts/train-perception.sh [OUT_DIR]   (default runs/perception)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --release --locked --bin latentdrive
bin="$CARGO_TARGET_DIR/release/latentdrive"
out="${1:-runs/perception}"
mkdir -p "$out"
"$bin" collect --seed 1 --out "$out/train.mcap"
"$bin" collect --seed 2 --episodes 300 --out "$out/test.mcap"
"$bin" perception train --data "$out/train.mcap" --out "$out/model" --resume
"$bin" perception eval --model "$out/model" --data "$out/test.mcap" --json | tee "$out/eval.json"
mkdir -p models/encoder-default
cp "$out/model/"{encoder.safetensors,model.safetensors,manifest.json,metrics.csv,grid.png,config.toml} models/encoder-default/
cp "$out/eval.json" models/encoder-default/eval.json
echo "models/encoder-default updated"
