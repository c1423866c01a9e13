#!/usr/bin/env python3
"""Write README.md's figures table from benchmarks/results/*.json (benchmarks/figures.py).

python scripts/figures_table.py          # rewrite the table in README.md
python scripts/figures_table.py --check  # exit 1 when README.md's table is not the results'
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.figures import ROOT, render_readme, table  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--check", action="store_true", help="only check that README.md is up to date"
    )
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md")
    args = parser.parse_args(argv)
    text = args.readme.read_text()
    try:
        new = render_readme(text, table())
    except ValueError as e:
        print(f"{args.readme}: {e}", file=sys.stderr)
        return 2
    if args.check:
        if new != text:
            print(
                f"{args.readme}: the figures table differs from benchmarks/results; "
                "run python scripts/figures_table.py",
                file=sys.stderr,
            )
            return 1
        return 0
    args.readme.write_text(new)
    print(f"{args.readme}: figures table written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
