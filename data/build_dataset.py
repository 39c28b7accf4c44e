#!/usr/bin/env python
"""Build a logged molecular-edit trajectory dataset from a molecule corpus.

    python data/build_dataset.py --input molecules.smi --objective qed --out data/qed-traj
    python data/build_dataset.py --input assay.csv --objective qed,column=pIC50 --out data/pic50

With no flags: the embedded default corpus, objective qed, output data/default-traj.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout

from dt.data.settings import BuildConfig  # noqa: E402
from dt.utils.cli import (cap_workers, interrupt_code, output_problem, quiet_interrupts, run,  # noqa: E402
                          storage_errors)
from dt.utils.parser import Group, Parser, UsageError, answer_early, usage_error  # noqa: E402


def build_parser() -> Parser:
    """build_dataset.py's command line: BuildConfig."""
    return Parser("data/build_dataset.py", [Group(BuildConfig, "the build (BuildConfig)")],
                  description=__doc__.split("\n\n")[0],
                  brief=[f.name for f in dataclasses.fields(BuildConfig)])


if __name__ == "__main__":
    quiet_interrupts()  # Ctrl-C while the imports below load: stop, no traceback
    answer_early(build_parser())  # --help and a bad flag, before RDKit and torch load

from dt.data.corpus import BuildError  # noqa: E402
from dt.data.builder import build_dataset  # noqa: E402


@storage_errors
def main(argv: list[str] | None = None) -> int:
    try:
        (cfg,) = build_parser().parse(argv)
    except UsageError as err:
        return usage_error(err)
    cfg.workers = cap_workers(cfg.workers)
    reason = output_problem(cfg.out, directory=True)
    if reason:  # before any work (the builder's own checks follow: an existing output...)
        print(f"error: cannot write --out {cfg.out}: {reason}", file=sys.stderr)
        return 2
    try:
        summary = build_dataset(cfg)
    except BuildError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        print("interrupted: nothing was written to the output directory", file=sys.stderr)
        return interrupt_code(err)
    t = summary.trajectories
    print(f"wrote {cfg.out}: {summary.molecules_accepted}/{summary.molecules_read} molecules, "
          f"{t['train']} train + {t['validation']} validation trajectories")
    for name, q in summary.returns.items():
        print(f"  return {name}: min {q['min']}  median {q['p50']}  max {q['max']}")
    d = summary.duplicates
    if d.get("rows"):
        print(f"  duplicates: {d['rows']} rows merged into {d['molecules']} molecules "
              f"({d['differing']} with differing values, averaged)")
    if summary.rejected:
        print("  rejected: " + ", ".join(f"{r} {n} (e.g. {summary.rejected_examples[r][0]})"
                                         for r, n in summary.rejected.items()))
    return 0


if __name__ == "__main__":
    run(main)
