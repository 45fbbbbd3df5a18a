#!/usr/bin/env bash
# Sets up (idempotent) and runs every test: the README's test command, and what CI runs.
#
# The test binaries are built once (`cargo test --no-run`), then run in two lanes at once, a
# package set each, every binary from its package's folder as `cargo test` runs it. Most long
# tests keep one core busy (a single learning test, the simulator's processes), so one lane
# alone leaves the other core idle. A line is printed as each binary ends, and a lane's whole
# output when the lane ends.
#   SEEKER_TEST_LANES=1 scripts/test.sh     # one lane: the binaries one after another
#   scripts/test.sh -- --nocapture          # arguments after -- go to every test binary
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
export SEEKER_PYTHON="$PWD/.venv/bin/python"
args=()
if [ "${1:-}" = "--" ]; then shift; args=("$@"); fi
LANES=${SEEKER_TEST_LANES:-2}
case $LANES in 1|2) ;; *) echo "test.sh: SEEKER_TEST_LANES is 1 or 2, not $LANES" >&2; exit 2 ;; esac
# The lanes, by package: each takes about half of the test time (seeker-cli's crash-safety
# and hostile-input harnesses against the learning, simulator and backbone tests).
lane_packages=("seeker-cli seeker-data" "seeker-model seeker-vision seeker-policy seeker-sim")

logs=$(mktemp -d)
trap 'rm -rf "$logs"' EXIT
# One build for all (the workspace's features unified, as `cargo test --workspace` builds);
# the JSON names each test binary and its package.
cargo test --workspace --locked --no-run --message-format=json-render-diagnostics > "$logs/build.json"
"$SEEKER_PYTHON" - "$logs/build.json" > "$logs/binaries" <<'PY'
import json, sys
for line in open(sys.argv[1]):
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["profile"]["test"]:
        print(m["manifest_path"].rsplit("/", 2)[-2], m["executable"])
PY

# Runs every test binary of the packages given, in order: prints one line per binary, writes
# the lane's log and one line per failed binary into $logs/failed.
run_lane() {
  local lane=$1; shift
  local pkg name exe t verdict
  for pkg in "$@"; do
    while read -r name exe; do
      [ "$name" = "$pkg" ] || continue
      echo "== $pkg: $(basename "$exe")" >> "$logs/lane$lane.log"
      t=$SECONDS; verdict=ok
      if ! (cd "crates/$pkg" && "$exe" ${args[@]+"${args[@]}"} < /dev/null) >> "$logs/lane$lane.log" 2>&1; then
        echo "$pkg: $(basename "$exe")" >> "$logs/failed"; verdict=FAILED
      fi
      # One line as each binary ends, so that a run cut short still shows how far it got.
      echo "test.sh: lane $lane: $pkg $(basename "$exe") $verdict in $((SECONDS - t)) s"
    done < "$logs/binaries"
  done
  echo $((SECONDS - start)) > "$logs/lane$lane.end"
}

start=$SECONDS
if [ "$LANES" = 1 ]; then
  run_lane 0 ${lane_packages[0]} ${lane_packages[1]}
  cat "$logs/lane0.log"
else
  run_lane 1 ${lane_packages[0]} &
  a=$!
  run_lane 2 ${lane_packages[1]} &
  b=$!
  wait $a || echo "lane 1 stopped early" >> "$logs/failed"
  wait $b || echo "lane 2 stopped early" >> "$logs/failed"
  for lane in 1 2; do
    echo "--- lane $lane (${lane_packages[lane - 1]}) ended after $(cat "$logs/lane$lane.end" 2>/dev/null || echo '?') s"
    cat "$logs/lane$lane.log"
  done
fi
# Every lane's package has binaries, and every package with binaries is in a lane.
for pkg in ${lane_packages[0]} ${lane_packages[1]}; do
  grep -q "^== $pkg: " "$logs"/lane*.log || echo "$pkg: no test binaries found" >> "$logs/failed"
done
while read -r name exe; do
  case " ${lane_packages[*]} " in *" $name "*) ;; *) echo "$name: in no lane of test.sh" >> "$logs/failed" ;; esac
done < "$logs/binaries"
if [ -s "$logs/failed" ]; then
  echo "test.sh: failed after $((SECONDS - start)) s:" >&2
  sed 's/^/  /' "$logs/failed" >&2
  exit 1
fi
echo "test.sh: every test binary passed in $((SECONDS - start)) s"
