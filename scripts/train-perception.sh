#!/usr/bin/env bash
# Reproduces a shipped encoder: records the data set (seed 1) and a test set (seed 2), trains
# with a recipe, evaluates it on the test set, and copies the model into a models/ folder.
#   scripts/train-perception.sh [OUT_DIR] [CONFIG] [INIT] [DEST]
# Defaults: runs/perception, config/encoder-default.toml (the default preset and seed, 3000
# steps, no augmentation: models/encoder-default, about half an hour on 2 cores), no INIT
# (random initialization), DEST models/encoder-default. INIT is a trained model folder to
# fine-tune from. models/encoder-augmented is
#   scripts/train-perception.sh runs/encoder-augmented config/encoder-augmented.toml \
#     models/encoder-default models/encoder-augmented
# (about 20 min). Only models/encoder-default keeps the decoder (model.safetensors); other
# folders get the encoder alone, which is all the actors need.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --release --locked --bin latentdrive
bin="$CARGO_TARGET_DIR/release/latentdrive"
out="${1:-runs/perception}"
config="${2:-config/encoder-default.toml}"
init="${3:-}"
dest="${4:-models/encoder-default}"
mkdir -p "$out"
# Data sets already recorded are kept (written under another name first, so a killed
# recording is never taken for a finished one).
if [[ ! -f "$out/train.mcap" ]]; then
  "$bin" collect --seed 1 --out "$out/train.partial.mcap"
  mv "$out/train.partial.mcap" "$out/train.mcap"
fi
if [[ ! -f "$out/test.mcap" ]]; then
  "$bin" collect --seed 2 --episodes 300 --out "$out/test.partial.mcap"
  mv "$out/test.partial.mcap" "$out/test.mcap"
fi
init_args=()
[[ -n "$init" ]] && init_args=(--init "$init")
"$bin" --config "$config" perception train --data "$out/train.mcap" --out "$out/model" --resume "${init_args[@]}"
"$bin" perception eval --model "$out/model" --data "$out/test.mcap" --json > "$out/eval.json"
cat "$out/eval.json"
mkdir -p "$dest"
cp "$out/model/"{encoder.safetensors,manifest.json,metrics.csv,grid.png,config.toml} "$dest/"
[[ "$dest" == models/encoder-default ]] && cp "$out/model/model.safetensors" "$dest/"
cp "$out/eval.json" "$dest/eval.json"
echo "$dest updated"
