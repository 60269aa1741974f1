#!/usr/bin/env bash
# Chaos against a running compose stack: kills, pauses and network-disconnects random role
# containers for a set time, one fault at a time, then prints a report: per fault, how long
# the role took to report again after it was restored; per actor, the sequence numbers the
# replay service never got (from its status); and whether learning went on.
#
#   docker/chaos.sh [--seconds S] [--fault-seconds F] [--seed N] [--project NAME] [--rest URL]
#
#   --seconds S        how long to go on making faults (default 120)
#   --fault-seconds F  how long each fault lasts (default 8; past the 3 s lease, so noticed)
#   --seed N           the random choice of faults and victims (default: the time)
#   --project NAME     the compose project (default: $COMPOSE_PROJECT_NAME, else "docker")
#   (the run's name is $LATENTDRIVE_RUN, else "compose", as config/compose.toml names it)
#   --rest URL         the router's REST endpoint (default http://127.0.0.1:$LATENTDRIVE_REST_PORT,
#                      port 8000 by default, as docker/compose.yaml publishes it)
#
# Exits 1 if a role did not report again within 120 s of being restored, if the learner made
# no update within 30 s after the last fault, or if the replay's accepted transitions did not
# advance over the run. Needs docker,
# curl and python3; the stack must be up (docker compose -f docker/compose.yaml up -d).
set -euo pipefail

seconds=120
fault_seconds=8
seed="$(date +%s)"
project="${COMPOSE_PROJECT_NAME:-docker}"
rest="http://127.0.0.1:${LATENTDRIVE_REST_PORT:-8000}"
recover_limit=120
while [ $# -gt 0 ]; do
  case "$1" in
    --seconds) seconds="$2"; shift 2 ;;
    --fault-seconds) fault_seconds="$2"; shift 2 ;;
    --seed) seed="$2"; shift 2 ;;
    --project) project="$2"; shift 2 ;;
    --rest) rest="$2"; shift 2 ;;
    -h|--help) sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "chaos: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
for n in "$seconds" "$fault_seconds" "$seed"; do
  [[ "$n" =~ ^[0-9]+$ ]] || { echo "chaos: not a whole number: $n" >&2; exit 2; }
done
RANDOM="$seed"
net="${project}_default"
run="${LATENTDRIVE_RUN:-compose}"

# status KEY FIELD: a field of a role's status (python expression over `v`), or "" when none.
statuses() { curl -sf --max-time 10 "$rest/latentdrive/$run/status/**" || echo '[]'; }
field() {
  statuses | python3 -c '
import json, sys
key, expr = sys.argv[1], sys.argv[2]
for r in json.load(sys.stdin):
    if r["key"].endswith(key):
        v = r["value"]
        print(eval(expr))
        break
' "$1" "$2"
}

containers() {
  docker ps -q --filter "label=com.docker.compose.project=$project" \
    --filter "label=com.docker.compose.service=$1"
}
status_key() {
  case "$1" in
    replay) echo "status/replay/0" ;;
    learner) echo "status/learner/0" ;;
    *) echo "" ;;
  esac
}

[ -n "$(containers replay)" ] || { echo "chaos: no replay container in project $project (is the stack up?)" >&2; exit 2; }
updates0="$(field status/learner/0 'v["updates"]')"
steps0="$(field status/replay/0 'v["env_steps"]')"
[ -n "$updates0" ] && [ -n "$steps0" ] || { echo "chaos: no learner or replay status at $rest" >&2; exit 2; }
echo "chaos: project $project, run $run, ${seconds}s of ${fault_seconds}s faults, seed $seed"
echo "chaos: before: learner $updates0 updates, replay $steps0 transitions accepted"

report=()
failed=0
end=$(( $(date +%s) + seconds ))
while [ "$(date +%s)" -lt "$end" ]; do
  services=(replay learner actor)
  service="${services[$(( RANDOM % 3 ))]}"
  mapfile -t ids < <(containers "$service")
  [ "${#ids[@]}" -gt 0 ] || continue
  victim="${ids[$(( RANDOM % ${#ids[@]} ))]}"
  faults=(kill pause disconnect)
  fault="${faults[$(( RANDOM % 3 ))]}"
  name="$(docker inspect -f '{{.Name}}' "$victim" | sed 's#^/##')"
  echo "chaos: $fault $name for ${fault_seconds}s"
  case "$fault" in
    kill) docker kill "$victim" >/dev/null ;;
    pause) docker pause "$victim" >/dev/null ;;
    disconnect) docker network disconnect "$net" "$victim" >/dev/null ;;
  esac
  sleep "$fault_seconds"
  case "$fault" in
    kill) docker start "$victim" >/dev/null ;;
    pause) docker unpause "$victim" >/dev/null ;;
    disconnect) docker network connect "$net" "$victim" >/dev/null ;;
  esac
  restored=$(date +%s)
  # Recovered: the role reports a status newer than the moment it was restored (for an
  # actor: every actor does, as many as there are actor containers).
  key="$(status_key "$service")"
  took=""
  while [ $(( $(date +%s) - restored )) -lt "$recover_limit" ]; do
    if [ -n "$key" ]; then
      fresh="$(field "$key" "int(v['t_ms'] > $(( restored * 1000 )))" 2>/dev/null || true)"
    else
      fresh="$(statuses | python3 -c '
import json, sys
since, want = int(sys.argv[1]), int(sys.argv[2])
n = sum(1 for r in json.load(sys.stdin) if "/status/actor/" in r["key"] and r["value"]["t_ms"] > since)
print(int(n >= want))' $(( restored * 1000 )) "${#ids[@]}" 2>/dev/null || true)"
    fi
    if [ "$fresh" = "1" ]; then
      took=$(( $(date +%s) - restored )); break
    fi
    sleep 1
  done
  if [ -z "$took" ]; then
    report+=("$fault $name: did not report again within ${recover_limit}s")
    failed=1
  else
    report+=("$fault $name (${fault_seconds}s): reporting again ${took}s after it was restored")
  fi
done

# Learning goes on: the learner's updates advance after the last fault (a killed learner
# resumes from its last checkpoint, so its count may be below the one before the run).
sleep 5
updates1="$(field status/learner/0 'v["updates"]' 2>/dev/null || true)"
learning=0
for _ in $(seq 1 30); do
  sleep 1
  now="$(field status/learner/0 'v["updates"]' 2>/dev/null || true)"
  if [ -n "$now" ] && [ -n "$updates1" ] && [ "$now" -gt "$updates1" ]; then
    learning=1; updates1="$now"; break
  fi
  [ -n "$updates1" ] || updates1="$now"
done
steps1="$(field status/replay/0 'v["env_steps"]')"
echo
echo "== chaos report (seed $seed)"
for line in "${report[@]}"; do echo "  $line"; done
statuses | python3 -c '
import json, sys
for r in json.load(sys.stdin):
    if r["key"].endswith("status/replay/0"):
        for a, rec in sorted(r["value"]["actors"].items(), key=lambda x: int(x[0])):
            lost = rec.get("missing", [])
            print(f"  actor {a}: {rec['"'"'batches'"'"']} batches received, {rec['"'"'gaps'"'"']} lost {lost}, "
                  f"{rec['"'"'duplicates'"'"']} duplicates, {rec['"'"'restarts'"'"']} restarts")
'
echo "  learner: ${updates0} → ${updates1:-?} updates; replay: ${steps0} → ${steps1:-?} transitions accepted"
if [ -n "$updates1" ] && [ "$updates1" -lt "$updates0" ]; then
  echo "  (the learner was killed and resumed from its last checkpoint: updates since it were made again)"
fi
if [ "$learning" -ne 1 ]; then
  echo "  learning did not go on (no update within 30 s after the faults)"; failed=1
fi
if [ -z "$steps1" ] || [ "$steps1" -le "$steps0" ]; then
  echo "  no transition was accepted"; failed=1
fi
[ "$failed" -eq 0 ] && echo "chaos: every role recovered and learning went on" || echo "chaos: FAILED"
exit "$failed"
