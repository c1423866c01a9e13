"""The pages' HTML: Jinja2 templates shipped with the package (``monitor/templates``), autoescaped.

Handlers in :mod:`plantfuse_station.monitor.web` gather the data; the templates lay it out. Every
value is escaped unless it is :class:`markupsafe.Markup` (the SVG charts of
:mod:`plantfuse_station.monitor.svg`, which escape their own text).
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import PurePosixPath
from typing import Any
from urllib.parse import quote

from jinja2 import Environment, PackageLoader, select_autoescape


def fmt_num(v: Any, digits: int = 3) -> str:
    """A table figure: ``digits`` significant digits, whole numbers from 10^4, an en dash for none."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def file_url(rel: str) -> str:
    """The ``/files/`` address of a path under the output folder."""
    return "/files/" + quote(str(rel))


@lru_cache(maxsize=1)
def environment() -> Environment:
    env = Environment(
        loader=PackageLoader("plantfuse_station.monitor", "templates"),
        autoescape=select_autoescape(["html", "htm"], default_for_string=True, default=True),
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["num"] = fmt_num
    env.filters["urlquote"] = lambda v: quote(str(v))
    env.filters["file_url"] = file_url
    env.filters["basename"] = lambda v: PurePosixPath(str(v)).name
    return env


def render(template: str, **context: Any) -> str:
    """``template`` (a file in ``templates/``) rendered with ``context``."""
    return environment().get_template(template).render(**context)
