#!/usr/bin/env bash
# Coverage-guided fuzzing of every decoder (fuzz/src/lib.rs) with AFL++ through cargo-afl, on
# stable Rust. Installs cargo-afl (and its AFL++) when it is missing, builds the instrumented
# harness, then fuzzes each target for a set time, starting from the committed corpus
# (fuzz/corpus/<target>/) and the seeds the harness makes from today's formats.
#
#   scripts/fuzz.sh [--seconds N] [--update-corpus] [--out DIR] [TARGET...]
#
#   --seconds N        time per target (default 10; the test command uses 10); runs of 60 s or
#                      less build the harness at AFL_OPT_LEVEL=1, longer ones at 3
#   --update-corpus    minimize what the run found (afl-cmin) into fuzz/corpus/<target>/
#   --out DIR          AFL++'s output folders (default: a temporary folder, removed after)
#   TARGET...          some of: wire messages config snapshot log dataset (default: all)
#
# Prints one line per target (executions, rate, corpus, crashes, hangs). Every crash or hang
# is copied to fuzz/regressions/<target>/ (which `cargo test -p latentdrive-fuzz` replays) and
# the script exits 1.
set -euo pipefail
cd "$(dirname "$0")/.."

AFL_VERSION=0.17.1
seconds=10
update=0
out=""
targets=()
while [ $# -gt 0 ]; do
  case "$1" in
    --seconds) seconds="${2:?--seconds needs a number}"; shift 2 ;;
    --update-corpus) update=1; shift ;;
    --out) out="${2:?--out needs a folder}"; shift 2 ;;
    -h|--help) awk 'NR > 1 && !/^#/ { exit } NR > 1' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    -*) echo "fuzz: unknown option $1 (see --help)" >&2; exit 2 ;;
    *) targets+=("$1"); shift ;;
  esac
done
case "$seconds" in ''|*[!0-9]*) echo "fuzz: --seconds must be a whole number" >&2; exit 2 ;; esac
all=(wire messages config snapshot log dataset)
[ ${#targets[@]} -gt 0 ] || targets=("${all[@]}")
for t in "${targets[@]}"; do
  [[ " ${all[*]} " == *" $t "* ]] || { echo "fuzz: no target $t (targets: ${all[*]})" >&2; exit 2; }
done

if ! cargo afl --version 2>/dev/null | grep -q "$AFL_VERSION"; then
  echo "fuzz: installing cargo-afl $AFL_VERSION (builds AFL++; a few minutes, once)"
  cargo install --locked --force cargo-afl --version "$AFL_VERSION"
fi

# Instrumented code never shares the main target folder. cargo-afl builds every crate as one
# codegen unit at AFL_OPT_LEVEL (its default 3). A run of a minute or less per target (the test
# command's 10 s) builds at 1: the harness built in 249–287 s, against 788 s at 3 (that build beside
# a training), at about the same executions per second (BENCHMARKS.md, "Fuzzing every decoder").
# Set AFL_OPT_LEVEL to choose.
if [ -z "${AFL_OPT_LEVEL:-}" ]; then
  if [ "$seconds" -le 60 ]; then export AFL_OPT_LEVEL=1; else export AFL_OPT_LEVEL=3; fi
fi
export CARGO_TARGET_DIR="${LATENTDRIVE_AFL_TARGET_DIR:-$HOME/.cache/latentdrive/target-afl}-O$AFL_OPT_LEVEL"
echo "== fuzz: building the harness (cargo afl build)"
cargo afl build --release --locked -p latentdrive-fuzz --features afl
harness="$CARGO_TARGET_DIR/release/latentdrive-fuzz"

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
[ -n "$out" ] || out="$tmp/out"
mkdir -p "$out"
"$harness" --seeds "$tmp/seeds"

export AFL_NO_UI=1 AFL_SKIP_CPUFREQ=1 AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1
export AFL_SUPPRESS_AFL_ENV_WARNING=1 AFL_QUIET=1
failed=0
printf '%-9s %12s %10s %8s %8s %6s\n' target executions "execs/s" corpus crashes hangs
for t in "${targets[@]}"; do
  input="$tmp/in-$t"
  mkdir -p "$input"
  cp "$tmp/seeds/$t"/* "$input/"
  if [ -d "fuzz/corpus/$t" ]; then cp fuzz/corpus/"$t"/* "$input/" 2>/dev/null || true; fi
  rm -rf "${out:?}/$t"
  # -c -: no CMPLOG (needs LLVM plugins); -t 2000: a hang is an input that takes 2 s;
  # -m 1024: an input that makes a decoder allocate past 1 GB is a crash.
  if ! cargo afl fuzz -V "$seconds" -c - -t 2000 -m 1024 -i "$input" -o "$out/$t" \
    -- "$harness" "$t" >"$out/$t.log" 2>&1; then
    echo "fuzz: afl-fuzz failed on $t; its log:" >&2
    tail -20 "$out/$t.log" >&2
    exit 1
  fi
  stats="$out/$t/default/fuzzer_stats"
  stat() { awk -v k="$1" '$1 == k { print $3 }' "$stats"; }
  printf '%-9s %12s %10s %8s %8s %6s\n' "$t" "$(stat execs_done)" "$(stat execs_per_sec)" \
    "$(stat corpus_count)" "$(stat saved_crashes)" "$(stat saved_hangs)"
  for kind in crashes hangs; do
    for f in "$out/$t/default/$kind"/id:*; do
      [ -e "$f" ] || continue
      mkdir -p "fuzz/regressions/$t"
      name="$kind-$(sha256sum "$f" | cut -c1-16)"
      cp "$f" "fuzz/regressions/$t/$name"
      echo "fuzz: $t: ${kind%es} saved as fuzz/regressions/$t/$name" >&2
      failed=1
    done
  done
  if [ "$update" = 1 ]; then
    rm -rf "$tmp/cmin-$t"
    cargo afl cmin -i "$out/$t/default/queue" -o "$tmp/cmin-$t" -t 2000 -m 1024 \
      -- "$harness" "$t" >"$out/$t.cmin.log" 2>&1
    mkdir -p "fuzz/corpus/$t"
    for f in "$tmp/cmin-$t"/*; do
      cp "$f" "fuzz/corpus/$t/$(sha256sum "$f" | cut -c1-16)"
    done
    echo "fuzz: $t: corpus now $(find "fuzz/corpus/$t" -type f | wc -l) files"
  fi
done
if [ "$failed" = 1 ]; then
  echo "fuzz: FAILED: inputs above crash or hang a decoder (replay: cargo test -p latentdrive-fuzz)" >&2
  exit 1
fi
echo "fuzz: no crash, no hang"
