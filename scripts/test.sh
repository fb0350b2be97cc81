#!/usr/bin/env bash
# The whole test suite on a fresh machine: installs what it needs, then runs pytest in two
# stages (docs/ARCHITECTURE.md, "The test suite"):
#   1. every case not marked `serial`, on TELE360_TEST_WORKERS pytest-xdist workers (2 by
#      default; one file per worker at a time, so a module's fixtures are built once);
#   2. the `serial` cases, alone: they create network namespaces (which make any Chromium on
#      the machine fail its loads) or measure rates another worker would slow.
# With arguments (test files, -k ...), one plain pytest run of just those.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh --tests
PY="${PYTHON:-python3}"
# --durations=15: the slowest cases, so a slow machine (or a test grown slow) shows in the log
# -p no:benchmark: pytest-benchmark, where a machine has it, is not ours (and warns on every xdist worker)
common=(-q -p no:cacheprovider -p no:benchmark --durations=15)
if [ $# -gt 0 ]; then
  exec "$PY" -m pytest "${common[@]}" "$@"
fi
workers="${TELE360_TEST_WORKERS:-2}"
# TELE360_TEST_LOCK=FILE: a machine several suites share; stage 1 holds FILE shared, stage 2
# (which makes network namespaces) exclusive, so neither breaks the other's browser cases
lock() { if [ -n "${TELE360_TEST_LOCK:-}" ]; then flock "$1" "$TELE360_TEST_LOCK" "${@:2}"; else "${@:2}"; fi; }
start=$(date +%s)
echo "test: stage 1 of 2, the parallel cases on $workers workers"
stage1=0
lock -s "$PY" -m pytest "${common[@]}" -n "$workers" --dist loadfile -m "not serial" || stage1=$?
echo "test: stage 1 ended with exit code $stage1 after $(( $(date +%s) - start )) s"
echo "test: stage 2 of 2, the serial cases (network namespaces, rates)"
stage2=0
lock -x "$PY" -m pytest "${common[@]}" -m serial || stage2=$?
echo "test: stage 2 ended with exit code $stage2; the suite took $(( $(date +%s) - start )) s"
[ "$stage1" = 0 ] && [ "$stage2" = 0 ]
