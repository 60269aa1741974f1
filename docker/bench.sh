#!/usr/bin/env bash
# Aggregate environment steps/s (all actors together) and learner updates/s with K actors, under
# docker compose and as plain processes on this machine, for K in 1 2 4 8 (or the arguments).
# Both measure the same way: every status through a zenohd REST port, twice, WINDOW s apart,
# after WARM s of warm-up; rates from the roles' own counters and timestamps.
#
#   docker/bench.sh [K ...]        (BENCH_WARM_S, BENCH_WINDOW_S, LATENTDRIVE_ACTOR_ENVS)
#
# Prints one JSON line per measurement and a Markdown table at the end.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"
counts=("${@:-1 2 4 8}"); read -r -a counts <<<"${counts[*]}"
warm="${BENCH_WARM_S:-45}"; window="${BENCH_WINDOW_S:-30}"
envs="${LATENTDRIVE_ACTOR_ENVS:-8}"; export LATENTDRIVE_ACTOR_ENVS="$envs"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/latentdrive/target}"
if docker compose version >/dev/null 2>&1; then compose=(docker compose); else compose=(docker-compose); fi
export COMPOSE_PROJECT_NAME="ldbench$$"
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
tmp="$(mktemp -d /tmp/latentdrive-bench.XXXXXX)"
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  "${compose[@]}" -f docker/compose.yaml down -v -t 5 >/dev/null 2>&1 || true
}
trap cleanup EXIT

# measure MODE K REST_URL RUN: one JSON line.
measure() {
  python3 - "$1" "$2" "$3" "$4" "$window" <<'PY'
import json, sys, time, urllib.request
mode, k, rest, run, window = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4], float(sys.argv[5])
def read():
    with urllib.request.urlopen(f"{rest}/latentdrive/{run}/status/**", timeout=10) as r:
        return {x["key"].split("/status/", 1)[1]: x["value"] for x in json.load(r)}
a = read(); time.sleep(window); b = read()
def rate(key, field):
    if key not in a or key not in b: return 0.0
    dt = (b[key]["t_ms"] - a[key]["t_ms"]) / 1e3
    return (b[key][field] - a[key][field]) / dt if dt > 0 else 0.0
actors = [key for key in b if key.startswith("actor/")]
steps = sum(rate(key, "env_steps") for key in actors)
updates = rate("learner/0", "updates")
print(json.dumps({"mode": mode, "actors": k, "actors_seen": len(actors), 
                  "env_steps_per_sec": round(steps, 1), "learner_updates_per_sec": round(updates, 1)}))
PY
}

docker/build.sh >/dev/null
results="$tmp/results.jsonl"
for k in "${counts[@]}"; do
  # Under compose.
  export LATENTDRIVE_REST_PORT="$(free_port)" LATENTDRIVE_ZENOH_PORT="$(free_port)"
  "${compose[@]}" -f docker/compose.yaml up -d --scale actor="$k" >/dev/null 2>&1
  sleep "$warm"
  measure compose "$k" "http://127.0.0.1:$LATENTDRIVE_REST_PORT" compose | tee -a "$results"
  "${compose[@]}" -f docker/compose.yaml down -v -t 5 >/dev/null 2>&1

  # Plain processes: the same roles, a zenohd on loopback (no auth), no containers.
  zport="$(free_port)"; rport="$(free_port)"; run="bench$k"
  cat >"$tmp/config.toml" <<TOML
[run]
name = "$run"
dir = "$tmp/$run"
[net]
mode = "client"
connect = ["tcp/127.0.0.1:$zport"]
TOML
  pids=()
  docker/bin/zenohd --no-multicast-scouting -l "tcp/127.0.0.1:$zport" --rest-http-port "$rport" \
    --cfg 'adminspace/enabled:true' >"$tmp/zenohd.log" 2>&1 & pids+=($!)
  bin="$CARGO_TARGET_DIR/release/latentdrive"
  "$bin" --config "$tmp/config.toml" replay >"$tmp/replay.log" 2>&1 & pids+=($!)
  "$bin" --config "$tmp/config.toml" learner >"$tmp/learner.log" 2>&1 & pids+=($!)
  for ((i = 0; i < k; i++)); do
    "$bin" --config "$tmp/config.toml" actor --id "$i" --actors "$k" --envs "$envs" >"$tmp/actor$i.log" 2>&1 & pids+=($!)
  done
  sleep "$warm"
  measure processes "$k" "http://127.0.0.1:$rport" "$run" | tee -a "$results"
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  pids=()
done

python3 - "$results" "$envs" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
by = {}
for r in rows: by.setdefault(r["actors"], {})[r["mode"]] = r
print(f"\n{sys.argv[2]} environments per actor\n")
print("| actors | compose env steps/s | processes env steps/s | compose learner updates/s | processes learner updates/s |")
print("| --- | --- | --- | --- | --- |")
for k in sorted(by):
    c, p = by[k].get("compose", {}), by[k].get("processes", {})
    print(f"| {k} | {c.get('env_steps_per_sec', '–')} | {p.get('env_steps_per_sec', '–')} | {c.get('learner_updates_per_sec', '–')} | {p.get('learner_updates_per_sec', '–')} |")
PY
