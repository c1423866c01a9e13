#!/usr/bin/env bash
# The test command of README.md. pytest's exit code 5 (no tests collected) is a failure here.
#   bash scripts/test.sh            the full suite (what .ci/run runs)
#   bash scripts/test.sh --quick    the quick subset: -m "not slow" (no captures, fits, real time,
#                                   browser; tests/conftest.py SLOW says which and why)
# Other arguments go to pytest.
set -uo pipefail
cd "$(dirname "$0")/.."
args=()
for a in "$@"; do
  if [ "$a" = "--quick" ]; then
    args+=(-m "not slow")
  else
    args+=("$a")
  fi
done
python3 -m pytest -q -p no:cacheprovider ${args[@]+"${args[@]}"}
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "test.sh: pytest collected no tests" >&2
  exit 1
fi
exit "$rc"
