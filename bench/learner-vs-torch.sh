#!/usr/bin/env bash
# LatentDrive's DQN update beside PyTorch's best variant (bench/dqn_torch.py), alternating in
# one script, one thread each, for the paper's network and the general setting's:
#
#   bench/learner-vs-torch.sh [--rounds 3] [--seconds 10] [--python PY]
#
# Run it on an otherwise idle machine (stop any study first). Prints one line per measurement
# and a summary per preset: LatentDrive's updates/s, PyTorch's best variant's, and their ratio
# (the medians over the rounds). PY (default: python3) needs torch and numpy.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=3
seconds=10
py=python3
while [ $# -gt 0 ]; do
  case "$1" in
    --rounds) rounds="$2"; shift 2 ;;
    --seconds) seconds="$2"; shift 2 ;;
    --python) py="$2"; shift 2 ;;
    -h|--help) sed -n 2,10p "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "learner-vs-torch: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
"$py" -c "import torch, numpy" 2>/dev/null || { echo "learner-vs-torch: $py lacks torch or numpy (pip install torch numpy)" >&2; exit 1; }
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/latentdrive/target}"
bin="$CARGO_TARGET_DIR/release/latentdrive"
[ -x "$bin" ] || cargo build --release --locked --bin latentdrive
export OMP_WAIT_POLICY=PASSIVE
log=$(mktemp)
for round in $(seq "$rounds"); do
  for preset in paper general; do
    cfg=()
    [ "$preset" = general ] && cfg=(--config config/general.toml)
    ld=$(LATENTDRIVE_BENCH_THREADS=1 "$bin" "${cfg[@]}" bench learner | python3 -c 'import json,sys; print(json.load(sys.stdin)["updates_per_sec"])')
    echo "round $round $preset latentdrive $ld" | tee -a "$log"
    "$py" bench/dqn_torch.py --preset "$preset" --threads 1 --seconds "$seconds" \
      | sed "s/^/round $round $preset torch /" | tee -a "$log"
  done
done
python3 - "$log" <<'EOF'
import json, statistics, sys
ld, best = {}, {}
for line in open(sys.argv[1]):
    parts = line.split(" ", 4)
    preset, who, rest = parts[2], parts[3], parts[4]
    if who == "latentdrive":
        ld.setdefault(preset, []).append(float(rest))
    elif rest.startswith('{"best"'):
        b = json.loads(rest)["best"]
        best.setdefault(preset, []).append((b["updates_per_sec"], b["variant"]))
print("| network | LatentDrive updates/s | PyTorch's best updates/s (variant) | LatentDrive ÷ PyTorch |")
print("| --- | --- | --- | --- |")
for preset in ld:
    l = statistics.median(ld[preset])
    t = statistics.median(u for u, _ in best.get(preset, [(float("nan"), "")]))
    variants = sorted({v for _, v in best.get(preset, [])})
    print(f"| {preset} | {l:.0f} | {t:.0f} ({', '.join(variants)}) | {l / t:.2f}× |")
EOF
rm -f "$log"
