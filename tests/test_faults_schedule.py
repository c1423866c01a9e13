"""Malformed or inconsistent schedules (issue 8, bad input): each is refused with an error that
names the file and the field, through the loader and through ``plantfuse run`` (exit code 2,
no traceback). Table-driven."""

from __future__ import annotations

from pathlib import Path

import pytest


from plantfuse_station.config import ConfigError  # noqa: E402
from plantfuse_station.operation.scheduler import load_schedule  # noqa: E402

GOOD_ENTRY = "  - {name: bench, every: 15min, plants: [A-01]}\n"

# name -> (schedule YAML, words the error must contain)
CASES = {
    "not yaml": ("entries: [\n", ["not valid YAML", "line"]),
    "a list": ("- a\n- b\n", ["expected a mapping"]),
    "no entries": ("timezone: UTC\n", ["entries", "required"]),
    "empty entries": ("entries: []\n", ["entries"]),
    "bad cron": (
        "entries:\n  - {name: a, cron: '61 * * * *', plants: [A]}\n",
        ["entries.0.cron", "not a valid cron"],
    ),
    "cron and every": (
        "entries:\n  - {name: a, cron: '0 8 * * *', every: 1h, plants: [A]}\n",
        ["exactly one of cron or every"],
    ),
    "neither cron nor every": (
        "entries:\n  - {name: a, plants: [A]}\n",
        ["exactly one of cron or every"],
    ),
    "bad duration": (
        "entries:\n  - {name: a, every: fast, plants: [A]}\n",
        ["entries.0.every", "not a duration"],
    ),
    "zero interval": ("entries:\n  - {name: a, every: 0s, plants: [A]}\n", ["entries.0.every"]),
    "no plants": (
        "entries:\n  - {name: a, every: 1h, plants: []}\n",
        ["entries.0", "exactly one of plants or positions"],
    ),
    "plants and positions": (
        "entries:\n  - {name: a, every: 1h, plants: [A], positions: [P]}\n",
        ["entries.0", "exactly one of plants or positions"],
    ),
    "duplicate names": (
        "entries:\n" + GOOD_ENTRY + GOOD_ENTRY,
        ["entry names must be unique", "bench"],
    ),
    "unknown timezone": (
        "timezone: Mars/Olympus\nentries:\n" + GOOD_ENTRY,
        ["timezone", "unknown timezone"],
    ),
    "bad window": (
        "entries:\n  - {name: a, every: 1h, window: {start: 7am, end: '19:00'}, plants: [A]}\n",
        ["entries.0.window.start"],
    ),
    "unknown key": ("entires:\n" + GOOD_ENTRY, ["entires", "not permitted"]),
    "bad overlap": ("overlap: sometimes\nentries:\n" + GOOD_ENTRY, ["overlap"]),
    "too many retries": ("retry: {attempts: 100}\nentries:\n" + GOOD_ENTRY, ["retry.attempts"]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_bad_schedule_names_the_field(name, tmp_path):
    text, words = CASES[name]
    p = tmp_path / "schedule.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_schedule(p)
    msg = str(ei.value)
    assert str(p) in msg
    for w in words:
        assert w in msg, f"{name}: {w!r} not in {msg}"


def test_good_schedule_loads(tmp_path):
    p = tmp_path / "schedule.yaml"
    p.write_text("entries:\n" + GOOD_ENTRY)
    assert load_schedule(p).entries[0].every == 900.0


def test_daemon_refuses_bad_schedule_without_a_traceback(tmp_path, capsys):
    from plantfuse_station.cli import main

    p = tmp_path / "schedule.yaml"
    p.write_text("entries:\n  - {name: a, cron: 'every morning', plants: [A]}\n")
    cfg = Path(__file__).parent / "configs" / "faults_pushbroom.yaml"
    assert main(["run", "--config", str(cfg), "--schedule", str(p), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "entries.0.cron" in err and "Traceback" not in err
