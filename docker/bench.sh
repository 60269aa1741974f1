#!/usr/bin/env bash
# Aggregate environment steps/s (all actors together), learner updates/s, the samples per insert
# held and each role's CPU with K actors, under docker compose and as plain processes on this
# machine, for K in 1 2 4 8 (or the arguments). Both run config/compose.toml's replay and learner
# settings and measure the same way: every status through a zenohd REST port, twice, WINDOW s
# apart, after WARM s of warm-up; rates from the roles' own counters and timestamps; CPU from
# each container's cgroup (cpuacct) or each process's /proc/PID/stat over the same window.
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

# measure MODE K REST_URL RUN [NAME=PID ...]: one JSON line. CPU: with PIDs, theirs; without,
# every running container's.
measure() {
  python3 - "$1" "$2" "$3" "$4" "$window" "${@:5}" <<'PY'
import json, subprocess, sys, time, urllib.request
mode, k, rest, run, window = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4], float(sys.argv[5])
pids = dict(a.split("=", 1) for a in sys.argv[6:])
def read():
    with urllib.request.urlopen(f"{rest}/latentdrive/{run}/status/**", timeout=10) as r:
        return {x["key"].split("/status/", 1)[1]: x["value"] for x in json.load(r)}
def cpu_seconds():
    out = {}
    if pids:
        for name, pid in pids.items():
            try:
                f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
                out[name] = (int(f[11]) + int(f[12])) / 100.0
            except OSError:
                pass
        return out
    ps = subprocess.run(["docker", "ps", "--no-trunc", "--format", "{{.ID}} {{.Names}}"],
                        capture_output=True, text=True).stdout.split("\n")
    for line in filter(None, ps):
        cid, name = line.split(" ", 1)
        try:
            out[name] = int(open(f"/sys/fs/cgroup/cpuacct/docker/{cid}/cpuacct.usage").read()) / 1e9
        except OSError:
            pass
    return out
a, ca, t0 = read(), cpu_seconds(), time.time()
time.sleep(window)
b, cb, t1 = read(), cpu_seconds(), time.time()
cores = {n: round((cb[n] - ca[n]) / (t1 - t0), 3) for n in cb if n in ca}
def rate(key, field):
    if key not in a or key not in b: return 0.0
    dt = (b[key]["t_ms"] - a[key]["t_ms"]) / 1e3
    return (b[key][field] - a[key][field]) / dt if dt > 0 else 0.0
actors = [key for key in b if key.startswith("actor/")]
steps = sum(rate(key, "env_steps") for key in actors)
updates = rate("learner/0", "updates")
def table(s, f):
    return s.get("replay/0", {}).get("table", {}).get(f, 0)
inserts, samples = (table(b, "inserts") - table(a, "inserts")), (table(b, "samples") - table(a, "samples"))
print(json.dumps({"mode": mode, "actors": k, "actors_seen": len(actors),
                  "env_steps_per_sec": round(steps, 1), "learner_updates_per_sec": round(updates, 1),
                  "samples_per_insert": round(samples / inserts, 1) if inserts else None,
                  "cores": cores, "cores_total": round(sum(cores.values()), 2)}))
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
  # compose.toml's replay and learner settings (its sections from [replay] on).
  sed -n '/^\[replay\]/,$p' config/compose.toml >>"$tmp/config.toml"
  pids=(); named=()
  docker/bin/zenohd --no-multicast-scouting -l "tcp/127.0.0.1:$zport" --rest-http-port "$rport" \
    --cfg 'adminspace/enabled:true' >"$tmp/zenohd.log" 2>&1 & pids+=($!); named+=("router=$!")
  bin="$CARGO_TARGET_DIR/release/latentdrive"
  "$bin" --config "$tmp/config.toml" replay >"$tmp/replay.log" 2>&1 & pids+=($!); named+=("replay=$!")
  "$bin" --config "$tmp/config.toml" learner >"$tmp/learner.log" 2>&1 & pids+=($!); named+=("learner=$!")
  for ((i = 0; i < k; i++)); do
    "$bin" --config "$tmp/config.toml" actor --id "$i" --actors "$k" --envs "$envs" >"$tmp/actor$i.log" 2>&1 & pids+=($!); named+=("actor-$i=$!")
  done
  sleep "$warm"
  measure processes "$k" "http://127.0.0.1:$rport" "$run" "${named[@]}" | tee -a "$results"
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
print("| actors | compose env steps/s | processes env steps/s | compose learner updates/s | processes learner updates/s | samples per insert (compose, processes) | cores (compose, processes) |")
print("| --- | --- | --- | --- | --- | --- | --- |")
for k in sorted(by):
    c, p = by[k].get("compose", {}), by[k].get("processes", {})
    print(f"| {k} | {c.get('env_steps_per_sec', '–')} | {p.get('env_steps_per_sec', '–')} | {c.get('learner_updates_per_sec', '–')} | {p.get('learner_updates_per_sec', '–')} | {c.get('samples_per_insert', '–')}, {p.get('samples_per_insert', '–')} | {c.get('cores_total', '–')}, {p.get('cores_total', '–')} |")
PY
