#!/usr/bin/env bash
# The test command of README.md. pytest's exit code 5 (no tests collected) is a failure here.
#   bash scripts/test.sh            the full suite (what .ci/run runs)
#   bash scripts/test.sh --quick    the quick subset: -m "not slow" (no captures, fits, real time,
#                                   browser; tests/conftest.py SLOW says which and why)
#   bash scripts/test.sh [--quick] ARGS...   ARGS go to one pytest run (a file, -k, -x, ...)
#
# Without ARGS the suite runs in two parts: first every module not judged on the wall clock, on
# every core (pytest-xdist, `--dist loadfile`: a module's tests and its fixtures on one worker),
# then the real-time modules (tests/conftest.py REALTIME) alone, one test at a time, so that no
# test beside them distorts a frame rate or a latency. PLANTFUSE_TEST_SERIAL=1 (or no
# pytest-xdist) runs everything in one process instead.
set -uo pipefail
cd "$(dirname "$0")/.."
marker=""
args=()
for a in "$@"; do
  if [ "$a" = "--quick" ]; then
    marker="not slow"
  else
    args+=("$a")
  fi
done

pytest_run() {  # pytest_run MARKER_EXPRESSION [PYTEST ARGS...]
  local m="$1"
  shift
  if [ -n "$m" ]; then
    python3 -m pytest -q -p no:cacheprovider -m "$m" "$@"
  else
    python3 -m pytest -q -p no:cacheprovider "$@"
  fi
}

and_marker() {  # and_marker EXTRA: the --quick marker (if any) and EXTRA
  if [ -n "$marker" ]; then echo "$marker and $1"; else echo "$1"; fi
}

parallel=1
if [ "${#args[@]}" -gt 0 ] || [ -n "${PLANTFUSE_TEST_SERIAL:-}" ] || [ "$(nproc)" -lt 2 ] \
    || ! python3 -c "import xdist" 2>/dev/null; then
  parallel=0
fi

if [ "$parallel" -eq 0 ]; then
  pytest_run "$marker" ${args[@]+"${args[@]}"}
  rc=$?
  if [ "$rc" -eq 5 ]; then
    echo "test.sh: pytest collected no tests" >&2
    exit 1
  fi
  exit "$rc"
fi

start=$(date +%s)
echo "test.sh: part 1 of 2, the modules not judged on the wall clock, on $(nproc) cores"
pytest_run "$(and_marker "not realtime")" -n auto --dist loadfile
rc1=$?
mid=$(date +%s)
echo "test.sh: part 1 took $((mid - start)) s; part 2 of 2, the real-time modules, one at a time"
pytest_run "$(and_marker "realtime")"
rc2=$?
end=$(date +%s)
echo "test.sh: part 2 took $((end - mid)) s; $((end - start)) s in all"
if [ "$rc1" -eq 5 ] && [ "$rc2" -eq 5 ]; then
  echo "test.sh: pytest collected no tests" >&2
  exit 1
fi
for rc in "$rc1" "$rc2"; do
  if [ "$rc" -ne 0 ] && [ "$rc" -ne 5 ]; then
    exit "$rc"
  fi
done
exit 0
