#!/usr/bin/env python3
"""Write docs/data_dictionary.md from the trait schema (processing/trait_schema.py).

python scripts/data_dictionary.py          # rewrite docs/data_dictionary.md
python scripts/data_dictionary.py --check  # exit 1 when the committed file is not what the schema gives
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from processing.trait_products import data_dictionary_markdown  # noqa: E402

TARGET = ROOT / "docs" / "data_dictionary.md"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--check", action="store_true", help="only check that the committed file is up to date"
    )
    parser.add_argument("--out", type=Path, default=TARGET)
    args = parser.parse_args(argv)
    text = data_dictionary_markdown()
    if args.check:
        if not args.out.exists() or args.out.read_text() != text:
            print(
                f"{args.out}: not what the trait schema gives; run python scripts/data_dictionary.py",
                file=sys.stderr,
            )
            return 1
        return 0
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
