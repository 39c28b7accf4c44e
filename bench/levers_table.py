#!/usr/bin/env python
"""One table of every lever measured by ``bench/levers.py``: its JSON outputs, row by row.

    python bench/levers_table.py bench/out/levers-qed.json bench/out/levers-logp.json ...

Each row is one (task, dataset, training steps, setting / sampling variant) of a levers run
(a setting trained on a subset of the dataset carries its size in its label, "prior_rd 50k"),
with its training wall time, validation loss, calibration MAD and Spearman on its task, the
drift of its compounds (SA and QED means, PAINS+Brenk pass rate, share with a ring of 8+
atoms), FCD against MOSES test, the draws per kept compound and uniqueness. A run's "data"
row (its training molecules) comes first, as the reference of its drift. ``--variants``
keeps only some sampling variants (default: all).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dt.generate.report import markdown  # noqa: E402

HEADER = ["task", "dataset", "steps", "setting", "train s", "val loss",
          "MAD", "Spearman", "SA", "QED", "PAINS+Brenk", "ring 8+", "FCD", "drawn/kept",
          "uniq"]


def rows_of(run: dict, variants: set[str] | None) -> list[list]:
    """The table rows of one levers JSON (its "data" row first)."""
    out = []
    dataset = Path(run["dataset"]).name
    for label, r in run["rows"].items():
        variant = label.split(" / ", 1)[-1]
        if label.startswith("data") or variants is None or variant in variants:
            out.append([run["task"], dataset, "" if label.startswith("data") else
                        run["steps"], label, r.get("train_s"), r.get("eval_loss"), r.get("mad"),
                        r.get("spearman"), r.get("sa_mean"), r.get("qed_mean"),
                        r.get("pass_all"), r.get("ring8_fraction"), r.get("fcd"),
                        r.get("drawn_per_kept"), r.get("uniqueness")])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="levers.py --json outputs")
    p.add_argument("--variants", default=None,
                   help="comma-separated sampling variants to keep (default: all)")
    args = p.parse_args(argv)
    variants = set(v.strip() for v in args.variants.split(",")) if args.variants else None
    rows = []
    for path in args.runs:
        try:
            run = json.loads(Path(path).read_text())
        except (OSError, ValueError) as err:
            print(f"error: cannot read {path}: {err}", file=sys.stderr)
            return 2
        rows += rows_of(run, variants)
    print(markdown(HEADER, rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
