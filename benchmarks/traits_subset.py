"""The traits benchmark on a subset of its families, into its own results folder, with a run record.

``python -m benchmarks traits`` runs both families (the snapshot's calibration alone takes ~10 min
on this 2-core machine) and writes over ``benchmarks/results/traits*``; this runs
:func:`benchmarks.bench_traits.run` for the families given, writing ``traits.json``,
``traits.run.json`` (:func:`benchmarks.__main__.run_record`, with the families and plant count),
``traits.leaves.json``, ``traits.log`` and the two plots into ``--out``:

    PLANTFUSE_TRAITS_PLANTS=4 python -m benchmarks.traits_subset pushbroom \\
        --out benchmarks/results/traits_pushbroom
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from benchmarks.__main__ import _cpu_seconds, run_record, source_state
from benchmarks.bench_traits import PLANTS, run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.traits_subset")
    parser.add_argument("families", nargs="+", choices=("pushbroom", "snapshot"))
    parser.add_argument("--out", type=Path, required=True, metavar="DIR")
    args = parser.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    t0, cpu0, load0, source = (
        time.perf_counter(),
        _cpu_seconds(),
        os.getloadavg()[0],
        source_state(),
    )
    figs = run(results_dir=out, families=tuple(args.families))
    for fig in figs:
        print(f"{fig.name}: {fig.value:.6g} {fig.unit}".rstrip(), flush=True)
    doc = {fig.name: fig.value for fig in figs}
    (out / "traits.json").write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    record = run_record(
        "traits", False, load0, time.perf_counter() - t0, source, _cpu_seconds() - cpu0
    )
    record["families"] = list(args.families)
    record["plants"] = int(os.environ.get("PLANTFUSE_TRAITS_PLANTS", str(PLANTS)))
    (out / "traits.run.json").write_text(json.dumps(record, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
