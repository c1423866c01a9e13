#!/usr/bin/env bash
# Lint, format and type checks (configured in pyproject.toml): `ruff check`, `ruff format --check`
# (line length 100: run `ruff format .` to fix) and mypy.
# Exits non-zero on any finding.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m ruff check .
python3 -m ruff format --check .
python3 -m mypy
