#!/usr/bin/env bash
# Stable-Baselines3's DQN and `latentdrive train` on the same task, one after the other on this
# machine (BENCHMARKS.md, "Against Stable-Baselines3"): the paper's setting on the right turn,
# 150 000 environment steps each, then 100 greedy episodes on the unseen seeds.
#
#   bench/peers.sh [--seeds "1 2 3"] [--out DIR]
#
# Writes DIR/sb3-seed-N.json (bench/sb3_dqn.py) and LatentDrive's experiment results
# (runs/experiments/peers-right-turn/results.csv, config/plans/peers-right-turn.toml), and
# prints both side by side. Needs the Python package with its bench extra in the venv that
# scripts/test-python.sh makes (it installs Stable-Baselines3 there if missing).
set -euo pipefail
cd "$(dirname "$0")/.."
seeds="1"
out="runs/peers"
while [ $# -gt 0 ]; do
  case "$1" in
    --seeds) seeds="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    -h|--help) sed -n 2,12p "$0"; exit 0 ;;
    *) echo "peers.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/latentdrive/target}"
venv="${LATENTDRIVE_VENV:-$HOME/.cache/latentdrive/venv}"
[ -x "$venv/bin/python" ] || { echo "peers.sh: run scripts/test-python.sh first (it makes $venv)" >&2; exit 1; }
"$venv/bin/python" -c "import stable_baselines3" 2>/dev/null || "$venv/bin/python" -m pip install -q "stable-baselines3>=2.3"
bin="$CARGO_TARGET_DIR/release/latentdrive"
[ -x "$bin" ] || cargo build --release --locked --bin latentdrive
mkdir -p "$out"
plan="$out/plan.toml"
so_far=""
for seed in $seeds; do
  so_far="${so_far:+$so_far, }$seed"
  echo "== seed $seed: Stable-Baselines3 DQN"
  OMP_WAIT_POLICY=PASSIVE "$venv/bin/python" bench/sb3_dqn.py --seed "$seed" --out "$out/sb3-seed-$seed.json"
  echo "== seed $seed: latentdrive (the paper's setting)"
  # The plan keeps every seed so far: its results table covers them all, and a run already
  # finished is not run again.
  sed "s/^seeds = .*/seeds = [$so_far]/" config/plans/peers-right-turn.toml > "$plan"
  "$bin" experiment --plan "$plan"
done
echo "== side by side"
for f in "$out"/sb3-seed-*.json; do cat "$f"; echo; done
cat runs/experiments/peers-right-turn/results.csv
