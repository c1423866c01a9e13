"""Checks of the paths an operator gives on the command line: one line naming what is wrong,
for the caller to print with exit code 2 (never a traceback)."""

from __future__ import annotations

import os
from pathlib import Path

MCAP_MAGIC = b"\x89MCAP0\r\n"


def output_dir_problem(path: Path, option: str = "--out") -> str:
    """'' if ``path`` is (or could be made) a writable folder, else why not. Creates it."""
    if path.exists() and not path.is_dir():
        return f"{option} {path}: exists and is not a folder"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        return f"{option} {path}: a part of the path is a file, not a folder"
    except NotADirectoryError:
        return f"{option} {path}: a part of the path is a file, not a folder"
    except PermissionError:
        return f"{option} {path}: cannot create the folder (permission denied; check the owner of its parent)"
    except OSError as e:
        return f"{option} {path}: cannot create the folder ({e.strerror})"
    if not os.access(path, os.W_OK | os.X_OK):
        return f"{option} {path}: not writable by this user (permission denied)"
    return ""


def mcap_input_problem(path: Path) -> str:
    """'' if ``path`` looks like an MCAP file (a readable file starting with the MCAP magic)."""
    if not path.exists():
        return f"{path}: no such file"
    if path.is_dir():
        return f"{path}: is a folder, not an MCAP file"
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as e:
        return f"{path}: cannot read ({e.strerror})"
    if not head:
        return f"{path}: is empty (0 bytes), not an MCAP file"
    if head != MCAP_MAGIC:
        return f"{path}: not an MCAP file (at byte 0: {head!r}, expected the MCAP magic {MCAP_MAGIC!r})"
    return ""
