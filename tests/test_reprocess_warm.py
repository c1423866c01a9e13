"""A reprocess worker imports the stages (and torch, when a correction may run) when it starts,
not in its first capture (issue 27)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from plantfuse_station.recordings.reprocess import (
    WARM_CORRECTION,
    WARM_MODULES,
    Job,
    warm_modules,
)

ROOT = Path(__file__).resolve().parents[1]


def _job(stages):
    return Job("c.mcap", "c", "/tmp/out", stages)


def test_warm_modules_follow_the_stages():
    assert warm_modules([_job(("fusion", "traits"))]) == WARM_MODULES
    assert set(WARM_CORRECTION) <= set(warm_modules([_job(("fusion", "correction"))]))
    assert set(WARM_CORRECTION) <= set(warm_modules([_job(None)]))  # the station's own stages


def test_worker_init_imports_the_warm_modules_and_survives_a_missing_one():
    code = (
        "import sys; from plantfuse_station.recordings.reprocess import _worker_init, WARM_MODULES;"
        "assert 'torch' not in sys.modules;"
        "_worker_init(None, 30, WARM_MODULES + ('calibration.reference_model', 'no_such_mod'));"
        "from plantfuse_station.stages.pipeline import available_stages;"
        "assert 'torch' in sys.modules and 'processing.figures' in sys.modules;"
        "assert 'correction' in available_stages(); print('ok')"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"
    assert "cannot import no_such_mod" in proc.stderr
