#!/usr/bin/env bash
# System test of the compose deployment: builds the images on this machine, brings the stack up
# with 4 actors, and asserts within bounded times that
#   - 4 actor liveliness tokens are on the router (zenohd's admin space, through REST),
#   - the replay status shows transitions from each of the 4 actors,
#   - the learner's updates advance and weights versions reach every actor,
#   - REST answers with JSON, and a server-sent-events subscription streams status,
#   - `latentdrive monitor` (monitor user) shows 4 actors alive,
#   - a client without credentials is refused,
# then stops one actor container and asserts the monitor shows 3 and the rest go on, and last
# runs docker/chaos.sh for 30 s (every role recovers from kills, pauses and disconnects, and
# learning goes on).
# Every wait is a retry within a stated bound, never one try: on a loaded 2-core CI machine the
# whole stack was once seen to stall for over 30 s (sample replies arriving > 10 s late).
# The stack is torn down on every exit, pass or fail. Needs docker, docker compose, curl, python3.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"

if docker compose version >/dev/null 2>&1; then compose=(docker compose); else compose=(docker-compose); fi
export COMPOSE_PROJECT_NAME="ldtest$$"
export LATENTDRIVE_REST_PORT="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')"
export LATENTDRIVE_ZENOH_PORT="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')"
export LATENTDRIVE_ACTOR_ENVS=2
run=compose
rest="http://127.0.0.1:$LATENTDRIVE_REST_PORT"
logs="${LATENTDRIVE_TEST_LOGS:-$(mktemp -d /tmp/latentdrive-compose.XXXXXX)}"
dc() { "${compose[@]}" -f docker/compose.yaml "$@"; }

cleanup() {
  dc logs --no-color >"$logs/compose.log" 2>&1 || true
  dc down -v --remove-orphans -t 5 >/dev/null 2>&1 || true
}
trap cleanup EXIT

fail() {
  echo "compose test FAILED: $*" >&2
  dc ps >&2 || true
  dc logs --no-color --tail 15 >&2 || true
  # Again after the logs, so that the last line of a CI log says which step failed.
  echo "compose test FAILED ($(date -u +%H:%M:%S)): $*" >&2
  exit 1
}

# wait_for SECONDS DESCRIPTION COMMAND...: runs COMMAND every 2 s until it succeeds.
wait_for() {
  local secs="$1" what="$2"; shift 2
  local deadline=$(( $(date +%s) + secs ))
  until "$@" >/dev/null 2>&1; do
    if [ "$(date +%s)" -ge "$deadline" ]; then fail "timed out after ${secs}s waiting for $what"; fi
    sleep 2
  done
  echo "ok: $what"
}

status_json() { curl -sf --max-time 10 "$rest/latentdrive/$run/status/**"; }

# check PYTHON_EXPR: evaluates the expression over `s` (key -> status JSON, keys relative to
# latentdrive/<run>/) and `tokens` (liveliness token keys); exit 0 when true.
check() {
  local expr="$1"
  status_json >"$logs/status.json" || return 1
  curl -sf --max-time 10 "$rest/@/*/router/token/**" >"$logs/tokens.json" || return 1
  python3 - "$expr" "$run" "$logs" <<'PY'
import json, sys
expr, run, logs = sys.argv[1], sys.argv[2], sys.argv[3]
pre = f"latentdrive/{run}/"
s = {r["key"][len(pre):]: r["value"] for r in json.load(open(f"{logs}/status.json")) if r["key"].startswith(pre)}
tokens = sorted({r["key"].split("/token/", 1)[1] for r in json.load(open(f"{logs}/tokens.json")) if "/token/" in r["key"]})
actors = {k: v for k, v in s.items() if k.startswith("status/actor/")}
alive = [t for t in tokens if t.startswith(pre + "alive/actor/")]
replay = s.get("status/replay/0", {})
learner = s.get("status/learner/0", {})
ok = eval(expr)
sys.exit(0 if ok else 1)
PY
}

echo "== building images"
docker/build.sh
echo "== compose up: router, replay, learner, 4 actors (logs in $logs)"
dc up -d --scale actor=4 >"$logs/up.log" 2>&1 || { cat "$logs/up.log" >&2; fail "compose up"; }

wait_for 120 "REST answering with JSON" check 'isinstance(s, dict)'
wait_for 180 "4 actor liveliness tokens" check 'len(alive) == 4'
wait_for 240 "transitions from each of the 4 actors in the replay status" \
  check 'len(replay.get("actors", {})) >= 4 and all(a["transitions"] > 0 for a in replay["actors"].values())'
wait_for 300 "the learner updating" check 'learner.get("updates", 0) > 0'
u1="$(status_json | python3 -c 'import json,sys; print(next(r["value"]["updates"] for r in json.load(sys.stdin) if r["key"].endswith("status/learner/0")))')"
wait_for 120 "learner updates advancing past $u1" check "learner.get('updates', 0) > $u1"
wait_for 300 "weights versions reaching all 4 actors" \
  check 'len(actors) >= 4 and all(a["policy_version"] >= 1 for a in actors.values())'

echo "== REST and server-sent events"
rest_values() { status_json | python3 -c 'import json,sys; v=json.load(sys.stdin); sys.exit(0 if isinstance(v, list) and v else 1)'; }
wait_for 60 "REST GET returning a non-empty JSON list" rest_values
# sse_streams: a 5 s server-sent-events subscription gets at least one event (kept in sse.txt).
sse_streams() {
  curl -s -N --max-time 5 -H 'Accept: text/event-stream' "$rest/latentdrive/$run/status/**" >"$logs/sse.txt" || true
  grep -q '^data:' "$logs/sse.txt"
}
wait_for 60 "server-sent events streaming status" sse_streams
echo "   ($(grep -c '^data:' "$logs/sse.txt") events in 5 s)"

net="${COMPOSE_PROJECT_NAME}_default"
monitor() {
  docker run --rm --network "$net" -e LATENTDRIVE_ZENOH_USER=monitor \
    -e LATENTDRIVE_ZENOH_PASSWORD=monitor-pw-change-me latentdrive:latest \
    --config /opt/latentdrive/config/compose.toml monitor --once-after 5
}
# monitor_shows N: one `latentdrive monitor` run shows N actors alive (kept in monitor-N.txt).
monitor_shows() { monitor >"$logs/monitor-$1.txt" 2>&1 && grep -q "actors alive: $1" "$logs/monitor-$1.txt"; }
wait_for 90 "monitor showing 4 actors alive" monitor_shows 4

echo "== a client without credentials is refused"
if docker run --rm --network "$net" latentdrive:latest --config /opt/latentdrive/config/compose.toml \
     status --role replay --timeout 3 >"$logs/refused.txt" 2>&1; then
  fail "a client without credentials got an answer: $(cat "$logs/refused.txt")"
fi
echo "ok: no credentials → no session"
monitor_status() {
  docker run --rm --network "$net" -e LATENTDRIVE_ZENOH_USER=monitor -e LATENTDRIVE_ZENOH_PASSWORD=monitor-pw-change-me \
    latentdrive:latest --config /opt/latentdrive/config/compose.toml status --role replay --timeout 5
}
wait_for 60 "the monitor user answered by the replay service" monitor_status

echo "== stop one actor"
# (no `| head` here: under pipefail, head closing the pipe early fails the test with SIGPIPE)
mapfile -t running < <(dc ps -q actor)
[ "${#running[@]}" -ge 1 ] || fail "no actor containers to stop"
victim="${running[0]}"
docker stop -t 10 "$victim" >/dev/null
inserts="$(status_json | python3 -c 'import json,sys; print(next(r["value"]["table"]["inserts"] for r in json.load(sys.stdin) if r["key"].endswith("status/replay/0")))' 2>/dev/null || echo 0)"
wait_for 30 "3 actor liveliness tokens after one stopped" check 'len(alive) == 3'
wait_for 60 "the other actors going on (replay inserts past $inserts)" check "replay['table']['inserts'] > $inserts + 50"
wait_for 90 "monitor showing 3 actors alive" monitor_shows 3

echo "== chaos: random kills, pauses and network disconnects for 30 s"
docker/chaos.sh --seconds 30 --fault-seconds 5 --seed 1 --project "$COMPOSE_PROJECT_NAME" \
  --rest "$rest" >"$logs/chaos.txt" 2>&1 || { cat "$logs/chaos.txt" >&2; fail "chaos"; }
sed -n '/== chaos report/,$p' "$logs/chaos.txt"
echo "compose test passed (logs in $logs)"
