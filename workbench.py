#!/usr/bin/env python
"""A design campaign in rounds: suggest compounds, measure them, observe the results, update.

    python workbench.py init --dir W --logs assay.csv --objective column=pIC50
    python workbench.py init --dir W --model runs/pic50            # or --dataset data/pic50-traj
    python workbench.py suggest --dir W --n 96 --out batch.csv     # --target pIC50=8.5
    python workbench.py observe --dir W results.csv
    python workbench.py update --dir W
    python workbench.py status --dir W

Everything lives in W (JSON, Parquet, safetensors, each written atomically): a killed command
loses at most itself and can be rerun; a second command on the same W while one runs fails at
once with a clear error. dt/campaign/workbench.py and docs/workbench.md describe the state and rules.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run from a checkout

from dt.utils.cli import (HelpFormatter, OneLineParser, UsageError, parse_bool,  # noqa: E402
                    quiet_interrupts, run)

if __name__ == "__main__":
    quiet_interrupts()  # Ctrl-C while the imports below load: stop, no traceback

from dt.campaign.workbench import UpdateSettings, Workbench, WorkbenchError  # noqa: E402




def _settings_flags(parser: argparse.ArgumentParser, only: tuple[str, ...] | None = None,
                    defaults: bool = True) -> None:
    """One flag per field of UpdateSettings (``only``: those fields); without ``defaults``
    each defaults to None, meaning "as recorded in the workbench"."""
    hints = typing.get_type_hints(UpdateSettings)
    group = parser.add_argument_group("training of updates")
    for f in dataclasses.fields(UpdateSettings):
        if only is not None and f.name not in only:
            continue
        group.add_argument(f"--{f.name}", type=hints[f.name],
                           default=f.default if defaults else None, help=f.metadata["help"]
                           + ("" if defaults else " Default: the value recorded at init."))


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(description=__doc__.split("\n\n")[0], formatter_class=HelpFormatter,
                     allow_abbrev=False)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    common = {"formatter_class": HelpFormatter, "allow_abbrev": False}

    p = sub.add_parser("init", help="Create a workbench from a model, a dataset or logs.",
                       **common)
    p.add_argument("--dir", required=True, help="The workbench directory (new or empty).")
    p.add_argument("--model", help="A trained molDT checkpoint with a measured objective "
                   "(copied into the workbench).")
    p.add_argument("--dataset", help="A molDT dataset with a measured objective, trained on; "
                   "its molecules and values are the observations of round 0.")
    p.add_argument("--logs", help="Logged results (.csv with a SMILES column and the measured "
                   "columns, or .sdf): the observations of round 0; with --objective and no "
                   "--model, a first model is trained on them.")
    p.add_argument("--objective", help="With --logs: the objective, as build_dataset.py "
                   "--objective, with at least one measured column (column=pIC50, "
                   "column=clearance:lower, qed,column=pIC50, or a spec file).")
    p.add_argument("--seed", type=int, default=0, help="Seed of every build, training and "
                   "suggestion of the campaign.")
    p.add_argument("--proxy", type=parse_bool, default=False, help="Also fit the learned proxy of "
                   "the measured objectives at every update (true/false).")
    p.add_argument("--progress", type=parse_bool, default=True, help="Progress bars (true/false).")
    _settings_flags(p)

    p = sub.add_parser("suggest", help="Propose a batch of new, diverse candidates.", **common)
    p.add_argument("--dir", required=True, help="The workbench directory.")
    p.add_argument("--n", type=int, default=96, help="Candidates in the batch.")
    p.add_argument("--target", help="Target, as generate.py --target (0.9, or name=value for "
                   "each objective). Default: the best value observed so far, per objective.")
    p.add_argument("--out", help="The batch as CSV (generate.py's columns plus round, rank).")
    p.add_argument("--oversample", type=int, default=4, help="Rollouts drawn per candidate "
                   "kept: the diverse subset is picked from n x this many.")
    p.add_argument("--filters", help="As generate.py --filters (pains,brenk,rings...).")
    p.add_argument("--progress", type=parse_bool, default=True, help="Progress bars (true/false).")

    p = sub.add_parser("observe", help="Add measured results (SMILES plus measured columns).",
                       **common)
    p.add_argument("--dir", required=True, help="The workbench directory.")
    p.add_argument("results", help="A .csv (a SMILES column, any case, and each measured "
                   "column of the objective) or .sdf file.")

    p = sub.add_parser("update", help="Fine-tune on everything observed so far.", **common)
    p.add_argument("--dir", required=True, help="The workbench directory.")
    p.add_argument("--progress", type=parse_bool, default=True, help="Progress bars (true/false).")
    _settings_flags(p, only=("steps", "minutes"), defaults=False)

    p = sub.add_parser("status", help="Rounds, best per objective, progress.png.", **common)
    p.add_argument("--dir", required=True, help="The workbench directory.")
    p.add_argument("--png", type=parse_bool, default=True, help="Write W/progress.png (true/false).")
    return parser


def _fmt(x: float) -> str:
    return "-" if x != x else f"{x:.4g}"


def _print_status(st: dict) -> None:
    print(f"workbench {st['dir']}: {st['rounds']} round(s), {st['observations']} "
          f"observations of {st['molecules']} molecules, {st['suggested']} suggested")
    for name, b in st["best"].items():
        print(f"best {name}: {b['value']:.4g}  {b['smiles']}  (round {b['round']})")
    names = st["objectives"]
    head = "| round | suggested | observed | " + " | ".join(
        f"{n} best | {n} top-10 mean | {n} best so far" for n in names) + " |"
    print(head)
    print("|" + "---|" * (3 + 3 * len(names)))
    for r in st["per_round"]:
        cells = [f"{_fmt(r[n]['best'])} | {_fmt(r[n]['top10_mean'])} | "
                 f"{_fmt(r[n]['best_so_far'])}" for n in names]
        print(f"| {r['round']} | {r['suggested']} | {r['observed']} | " + " | ".join(cells) + " |")
    m = st.get("model")
    if m:
        print(f"model: version {m.get('version')}, trained on {m.get('observations')} "
              f"observations at {m.get('trained_at')} ({m.get('steps', 0)} steps, warm start: "
              f"{m.get('warm_start', 'n/a')})")
    if st.get("png"):
        print(f"wrote {st['png']}")


def _quiet_libraries() -> None:
    """Keep the console to the progress bars, and a log file free of bar redraws (as train.py
    does)."""
    import datasets
    import transformers

    transformers.logging.set_verbosity_error()
    if not sys.stderr.isatty():
        datasets.disable_progress_bars()
        transformers.utils.logging.disable_progress_bar()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            raise UsageError("give a command: init, suggest, observe, update or status "
                             "(--help explains each)")
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.command in ("init", "update"):
        _quiet_libraries()
    try:
        if args.command == "init":
            settings = UpdateSettings(**{f.name: getattr(args, f.name)
                                         for f in dataclasses.fields(UpdateSettings)})
            wb = Workbench.create(args.dir, model=args.model, dataset=args.dataset,
                                  logs=args.logs, objective=args.objective, seed=args.seed,
                                  proxy=args.proxy, settings=settings, progress=args.progress)
            st = wb.status(png=False)
            print(f"workbench {args.dir} created: objective {', '.join(st['objectives'])}, "
                  f"{st['observations']} observations in round 0")
        elif args.command == "suggest":
            from dt.chem.metrics import drift_profile

            rows = Workbench(args.dir).suggest(args.n, args.target, args.out, args.oversample,
                                               args.filters, progress=args.progress)
            rnd = rows[0]["round"] if rows else "-"
            print(f"round {rnd}: {len(rows)} candidates, none suggested or observed before")
            if rows:
                d = drift_profile([r["smiles"] for r in rows], max_molecules=None)
                print(f"drift: SA {d['sa_mean']:.2f}  QED {d['qed_mean']:.3f}  PAINS+Brenk "
                      f"pass {d['pass_all']:.2f}  ring of 8+ atoms {d['ring8_fraction']:.1%}")
            if args.out:
                print(f"wrote {args.out}")
        elif args.command == "observe":
            rep = Workbench(args.dir).observe(args.results)
            if rep.already_observed:
                print(f"{args.results} was observed before (round {rep.round}): nothing added")
                return 0
            print(f"round {rep.round}: {rep.accepted} of {rep.rows} rows accepted "
                  f"({rep.suggested} suggested, {rep.unsuggested} never suggested, "
                  f"{rep.repeats} observed before)")
            if rep.unsuggested:
                print(f"note: {rep.unsuggested} compound(s) were never suggested by this "
                      "workbench: kept, flagged suggested=false", file=sys.stderr)
            if rep.skipped:
                print("skipped: " + ", ".join(f"{k} {v}" for k, v in rep.skipped.items()),
                      file=sys.stderr)
            if rep.ignored_columns:
                print(f"note: ignored columns {', '.join(rep.ignored_columns)} (not measured "
                      "objectives of this workbench)", file=sys.stderr)
        elif args.command == "update":
            stamp = Workbench(args.dir).update(args.steps, args.minutes, progress=args.progress)
            print(f"model version {stamp['version']}: {stamp['steps']} steps on "
                  f"{stamp['observations']} observations ({stamp['train_seconds']:.0f} s; "
                  f"warm start: {stamp['warm_start']}; {stamp['init']})")
        else:
            _print_status(Workbench(args.dir).status(png=args.png))
    except WorkbenchError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    run(main, "interrupted (the workbench keeps its state before this command)")
