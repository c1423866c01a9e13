"""Plant ids: what a capture's plant may be called.

A plant id names files (``<station>_<plant>_<UTC>Z.mcap``), product folders and the page's
``/plants/<id>``, so it is checked, never rewritten: a refused id says the pattern and the first
character that breaks it. The pattern (README, "Plant ids"): letters, digits, ``.``, ``_`` and
``-``, the first a letter or a digit, at most 64 characters.
"""

from __future__ import annotations

import re

PLANT_ID_PATTERN = r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}"
PLANT_ID_RULE = (
    "letters, digits, '.', '_' and '-', the first a letter or digit, at most 64 characters"
)
_FULL = re.compile(PLANT_ID_PATTERN)
_ALLOWED = re.compile(r"[A-Za-z0-9._-]")


def plant_id_problem(plant_id: object) -> str:
    """'' for a valid plant id, else why not (the pattern and the offending character named)."""
    if not isinstance(plant_id, str) or not plant_id:
        return f"plant id {plant_id!r} is empty or not text: a plant id matches {PLANT_ID_PATTERN} ({PLANT_ID_RULE})"
    if _FULL.fullmatch(plant_id):
        return ""
    if len(plant_id) > 64:
        why = f"it has {len(plant_id)} characters"
    elif not plant_id[0].isascii() or not plant_id[0].isalnum():
        why = f"it starts with {plant_id[0]!r}"
    else:
        k = next(i for i, c in enumerate(plant_id) if not _ALLOWED.fullmatch(c))
        why = f"{plant_id[k]!r} at offset {k} is not allowed"
    return f"plant id {plant_id!r} is not valid ({why}): a plant id matches {PLANT_ID_PATTERN} ({PLANT_ID_RULE})"


def check_plant_id(plant_id: str) -> str:
    """``plant_id`` if valid; ValueError naming the pattern otherwise."""
    problem = plant_id_problem(plant_id)
    if problem:
        raise ValueError(problem)
    return plant_id
