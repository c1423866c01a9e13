#!/usr/bin/env bash
# Lint and type checks (configured in pyproject.toml): `ruff check` (no formatting) and mypy.
# Exits non-zero on any finding.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m ruff check .
python3 -m mypy
