#!/usr/bin/env python
"""Propose compounds with a target property profile from a trained molDT model.

    python generate.py --model runs/qed --target 0.9 --num 500 --out hits.csv
    python generate.py --model runs/multi --target logp=2.5,tpsa=60 --num 200 --out m.csv
    python generate.py --model runs/qed --sweep 0.5:0.9:5 --out sweep.csv
    python generate.py --model priors/moses --num 1000 --out prior.csv

Without --target it prints what targets make sense (the training return range); a prior
(a return-free model) samples unconditionally and takes no target.
"""

from __future__ import annotations

import csv
import sys
import warnings
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run from a checkout

from dt.cli import HelpFormatter, quiet_interrupts, run  # noqa: E402

if __name__ == "__main__":
    quiet_interrupts()  # Ctrl-C while the imports below load: stop, no traceback

import numpy as np  # noqa: E402
from transformers import HfArgumentParser  # noqa: E402

from dt.chem import to_mol  # noqa: E402
from dt.files import unwritable_reason, write_atomic  # noqa: E402
from dt.calibration import loglik_threshold  # noqa: E402
from dt.metrics import (calibration, calibration_table, drift_profile,  # noqa: E402
                        internal_diversity, is_novel, novelty, passes_filters, uniqueness)
from dt.dataset import load_training_molecules  # noqa: E402
from dt.grammar import ring_sizes_of  # noqa: E402
from dt.objectives import describe  # noqa: E402
from dt.scoring import Scorer, ScoringError, default_workers  # noqa: E402
from dt.policy import Policy, SamplingError, extrapolation_warning, parse_target  # noqa: E402
from dt.sampling import SamplingConfig, check_config, rollout  # noqa: E402

DEFAULT_MODEL = "runs/default"


@dataclass
class GenerateArguments:
    model: str = field(default=DEFAULT_MODEL, metadata={
        "help": "Checkpoint directory written by train.py (default: the main job's model)."})
    target: str | None = field(default=None, metadata={
        "help": "Target return: one number for a one-objective model (0.9), or name=value "
                "for each objective (qed=0.9,logp=2.5). Omit it to see the training range."})
    num: int = field(default=100, metadata={"help": "Compounds to return."})
    out: str | None = field(default=None, metadata={
        "help": "Output table (.csv). With --sweep: the calibration table."})
    sdf: str | None = field(default=None, metadata={"help": "Also write the compounds as SDF."})
    grid: str | None = field(default=None, metadata={
        "help": "PNG file: a grid of the top compounds (closest to the target) with scores."})
    sweep: str | None = field(default=None, metadata={
        "help": "LOW:HIGH:N: N targets across a range (one-objective models, or the first "
                "objective with the others at their training median); writes a calibration "
                "table (--out) and plot (PNG beside it)."})
    temperature: float | None = field(default=None, metadata={
        "help": "Sampling temperature. Default: the value saved with the model, chosen by "
                "train.py from a calibration sweep on the validation molecules."})
    top_k: int = field(default=0, metadata={"help": "Sample from the k most likely actions (0: off)."})
    top_p: float = field(default=1.0, metadata={"help": "Nucleus sampling mass (1: off)."})
    greedy: bool = field(default=False, metadata={"help": "Take the most likely action."})
    max_steps: int | None = field(default=None, metadata={
        "help": "Step limit per rollout (default: the grammar's max length + 1)."})
    start: str | None = field(default=None, metadata={
        "help": "SMILES of a start fragment: every compound begins with its actions."})
    tolerance: float | None = field(default=None, metadata={
        "help": "Keep only compounds whose achieved value lies within this of the target "
                "(every objective), sampling more until --num are found or --max_draws."})
    max_draws: int | None = field(default=None, metadata={
        "help": "Cap on rollouts drawn with --tolerance (default 20 x --num)."})
    batch_size: int = field(default=256, metadata={"help": "Rollouts run together."})
    workers: int | None = field(default=None, metadata={
        "help": "Scoring processes beside the main one (0: score in the main process). With "
                "workers a batch runs as two lanes, one scored while the other steps, so "
                "rollouts cost little more than their scoring. Default: one per CPU core "
                "beside the main process, at most 8."})
    guidance: float | None = field(default=None, metadata={
        "help": "Classifier-free guidance weight w: logits = uncond + w (cond - uncond), for "
                "models trained with --return_dropout (1: the conditional policy, 0: the "
                "unconditional one). Default: the value calibrated by train.py."})
    filters: str | None = field(default=None, metadata={
        "help": "Keep only compounds that pass these filters (comma-separated): the RDKit "
                "FilterCatalogs pains, brenk, nih, zinc, and rings (every ring of a size the "
                "training corpus has); sampling more until --num pass or --max_draws."})
    reject_unlikely: bool = field(default=False, metadata={
        "help": "Reject a compound whose least likely step is less likely (under the model) "
                "than that of all but --loglik_quantile of the validation molecules, and "
                "sample more: the analogue of a SMILES model discarding invalid strings."})
    loglik_quantile: float = field(default=0.05, metadata={
        "help": "With --reject_unlikely: the share of real (validation) molecules that would "
                "be rejected; higher rejects more."})
    seed: int = field(default=0, metadata={"help": "Seed: the same seed gives the same compounds."})


def _fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


def _describe_range(policy: Policy) -> str:
    rng = policy.return_range()
    lines = [f"model {policy.path} is conditioned on: {', '.join(policy.names)}",
             "training return range (final-molecule scores):"]
    for name in policy.names:
        q = rng.get(name, {})
        lines.append(f"  {name}: min {q.get('min')}  p05 {q.get('p05')}  median {q.get('p50')}"
                     f"  p95 {q.get('p95')}  max {q.get('max')}")
    p95 = [rng.get(n, {}).get("p95", 1) for n in policy.names]
    example = str(p95[0]) if len(p95) == 1 else ",".join(f"{n}={v}" for n, v in zip(policy.names, p95))
    lines.append(f"targets between p05 and p95 are well supported; e.g. --target {example}")
    return "\n".join(lines)


class _Acceptance:
    """Which compounds --tolerance, --filters and --reject_unlikely keep, and why the others
    were rejected (counted by reason)."""

    def __init__(self, policy, args):
        self.tolerance = args.tolerance
        self.filters = [f.strip().upper() for f in args.filters.split(",")] if args.filters else []
        self.rings = "RINGS" in self.filters  # ring sizes the corpus has, not a catalog
        self.filters = [f for f in self.filters if f != "RINGS"]
        if self.filters:
            passes_filters(None, self.filters)  # ValueError (one line) for an unknown name
        self.ring_sizes = set(policy.grammar.ring_sizes or [])
        if self.rings and not self.ring_sizes:
            raise SamplingError(f"--filters rings: model {policy.path} does not know its "
                                "corpus's ring sizes (its dataset predates them)")
        self.threshold = None
        if args.reject_unlikely:
            if not 0 < args.loglik_quantile < 1:
                raise SamplingError("--loglik_quantile must lie in (0, 1)")
            self.threshold = loglik_threshold(policy, args.loglik_quantile)
            if self.threshold is None:
                raise SamplingError(f"model {policy.path} has no validation likelihoods: "
                                    "train it with --calibrate_rollouts > 0")
        self.rejected = Counter()

    @property
    def active(self) -> bool:
        return (self.tolerance is not None or bool(self.filters) or self.rings
                or self.threshold is not None)

    def __call__(self, r) -> bool:
        if not r.smiles:
            self.rejected["empty"] += 1
        elif self.tolerance is not None and not np.all(np.abs(r.achieved - r.target)
                                                       <= self.tolerance):
            self.rejected[f"outside --tolerance {self.tolerance}"] += 1
        elif self.threshold is not None and r.min_step_loglik < self.threshold:
            self.rejected["unlikely (--reject_unlikely)"] += 1
        elif self.filters and not passes_filters(to_mol(r.smiles), self.filters):
            self.rejected[f"fails {'+'.join(self.filters)}"] += 1
        elif self.rings and not set(ring_sizes_of([r.smiles])) <= self.ring_sizes:
            self.rejected["a ring size the corpus lacks"] += 1
        else:
            return True
        return False


def _draw(policy, target, args, cfg, scorer) -> tuple[list, int, Counter]:
    """Rollouts for one target vector; with --tolerance, --filters or --reject_unlikely,
    sample until --num are kept (or --max_draws). Returns (kept, drawn, rejections)."""
    accept = _Acceptance(policy, args)
    if not accept.active:
        results = rollout(policy, np.tile(target, (args.num, 1)), cfg, scorer, progress=True)
        return results, args.num, accept.rejected
    cap = args.max_draws or 20 * args.num
    kept, drawn, rnd = [], 0, 0
    while len(kept) < args.num and drawn < cap:
        n = min(max(args.batch_size, args.num), cap - drawn)
        cfg_r = replace(cfg, seed=cfg.seed + 1_000_003 * rnd)
        batch = rollout(policy, np.tile(target, (n, 1)), cfg_r, scorer, progress=True)
        drawn += n
        rnd += 1
        kept += [r for r in batch if accept(r)]
    if len(kept) < args.num:
        print(f"warning: only {len(kept)} of {drawn} drawn compounds were kept "
              f"(cap --max_draws {cap})", file=sys.stderr)
    return kept[:args.num], drawn, accept.rejected


def _rows(policy, results, training) -> list[dict]:
    names = policy.names
    novel = is_novel([r.smiles for r in results], training) if training is not None else None
    rows = []
    for i, r in enumerate(results):
        row = {"smiles": r.smiles}
        for j, n in enumerate(names):
            row[f"target_{n}"] = round(float(r.target[j]), 4)
        for j, n in enumerate(names):
            row[n] = round(float(r.achieved[j]), 4)
        for key, v in describe(r.smiles).items():
            if key not in names:  # an objective column already holds the same value
                row[key] = round(float(v), 4)
        row["novel"] = "" if novel is None else bool(novel[i])
        row["steps"] = r.steps
        row["stopped"] = r.stopped
        row["min_step_loglik"] = round(r.min_step_loglik, 3)
        rows.append(row)
    return rows


def _write_csv(path: str, rows: list[dict]) -> None:
    def write(tmp):
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    if rows:
        write_atomic(path, write)


def _write_sdf(path: str, rows: list[dict]) -> None:
    from rdkit import Chem

    def write(tmp):
        w = Chem.SDWriter(tmp)
        for row in rows:
            mol = to_mol(row["smiles"])
            if mol is None:
                continue
            for k, v in row.items():
                if k != "smiles":
                    mol.SetProp(k, str(v))
            w.write(mol)
        w.close()
    write_atomic(path, write)


def _write_grid(path: str, rows: list[dict], names: list[str], n: int = 12) -> None:
    """The ``n`` compounds closest to the target (a prior's: the first ``n``), each labelled
    with its row in the table, its SMILES, target and achieved values, under a title."""
    from PIL import Image, ImageDraw, ImageFont
    from rdkit.Chem import Draw

    def err(row):
        return sum(abs(row[k] - row[f"target_{k}"]) for k in names)
    indexed = [(i, r) for i, r in enumerate(rows) if r["smiles"]]
    top = sorted(indexed, key=lambda ir: err(ir[1]))[:n]
    mols = [to_mol(r["smiles"]) for _, r in top]

    def legend(i: int, r: dict) -> str:
        smi = r["smiles"] if len(r["smiles"]) <= 38 else r["smiles"][:35] + "..."
        if names:
            values = ", ".join(f"{k} {r[k]:.2f} (target {r[f'target_{k}']:g})" for k in names)
        else:  # a prior's compounds: their drug-likeness
            values = f"qed {r['qed']:.2f}, sa {r['sa']:.2f}"
        return f"row {i}: {values}\n{smi}"
    grid = Draw.MolsToGridImage(mols, molsPerRow=4, subImgSize=(300, 240),
                                legends=[legend(i, r) for i, r in top])
    title = (f"molDT: the {len(top)} of {len(rows)} compounds closest to the target"
             if names else f"molDT: the first {len(top)} of {len(rows)} compounds (a prior)")
    img = Image.new("RGB", (grid.width, grid.height + 36), "white")
    img.paste(grid, (0, 36))
    try:
        font = ImageFont.load_default(size=20)
    except TypeError:  # Pillow < 10.1 has one size
        font = ImageFont.load_default()
    ImageDraw.Draw(img).text((10, 8), title, fill="black", font=font)
    write_atomic(path, lambda tmp: img.save(tmp, format="PNG"))


def _drift_lines(policy, smiles: list[str]) -> list[str]:
    """Realism of the compounds beside the model's training molecules (saved with it)."""
    gen = drift_profile(smiles, max_molecules=None)
    ref = policy.metadata.get("reference", {})

    def pair(key: str, fmt: str) -> str:
        theirs = f" (training {ref[key]:{fmt}})" if key in ref else ""
        return f"{gen[key]:{fmt}}{theirs}"
    return [f"drift: SA {pair('sa_mean', '.2f')}  QED {pair('qed_mean', '.3f')}  "
            f"PAINS+Brenk pass {pair('pass_all', '.2f')}  ring of 8+ atoms "
            f"{pair('ring8_fraction', '.1%')}"]


def _summary(policy, results, training, drawn: int, rejected: Counter) -> str:
    smiles = [r.smiles for r in results if r.smiles]
    n = len(results)
    stopped = sum(r.stopped for r in results)
    lines = [f"{n} compounds ({drawn} drawn): {stopped} stopped by themselves, "
             f"{n - stopped} cut at the step limit"]
    if rejected:
        lines.append("rejected: " + ", ".join(f"{k} {v}" for k, v in rejected.most_common()))
    lines += [f"validity {len(smiles) / max(n, 1):.3f}  uniqueness {uniqueness(smiles):.3f}"
              + (f"  novelty {novelty(smiles, training):.3f}" if training is not None else "")
              + f"  internal diversity {internal_diversity(smiles):.3f}"]
    if smiles:
        lines += _drift_lines(policy, smiles)
    if not policy.conditional:
        return "\n".join(lines)
    ach = np.stack([r.achieved for r in results]) if results else np.zeros((0, len(policy.names)))
    for j, name in enumerate(policy.names):
        tgt = results[0].target[j] if results else float("nan")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            lines.append(f"{name}: achieved {np.nanmean(ach[:, j]):.3f} ± {np.nanstd(ach[:, j]):.3f}"
                         f"  (target {tgt:g}, mean |error| {np.nanmean(np.abs(ach[:, j] - tgt)):.3f})")
    order = np.argsort(np.abs(ach - np.stack([r.target for r in results])).sum(1)) if results else []
    lines.append("closest to the target:")
    for i in list(order)[:5]:
        r = results[i]
        lines.append("  " + r.smiles + "  " + " ".join(f"{k}={v:.3f}" for k, v in
                                                       zip(policy.names, r.achieved)))
    return "\n".join(lines)


def _sweep(policy, args, cfg, scorer, training) -> int:
    try:
        lo, hi, n = args.sweep.split(":")
        lo, hi, n = float(lo), float(hi), int(n)
        if n < 2 or hi <= lo:
            raise ValueError
    except ValueError:
        return _fail(f"cannot read --sweep {args.sweep!r}: use LOW:HIGH:N with LOW < HIGH, N >= 2")
    names = policy.names
    base = np.array([policy.return_range().get(k, {}).get("p50", 0.0) for k in names])
    all_t, all_a, stopped = [], [], []
    for value in np.linspace(lo, hi, n):
        target = base.copy()
        target[0] = value
        res = rollout(policy, np.tile(target, (args.num, 1)), cfg, scorer, progress=True)
        all_t += [value] * len(res)
        all_a += [r.achieved[0] for r in res]
        stopped.append(round(float(np.mean([r.stopped for r in res])), 3))
    table = [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}
             for row in calibration_table(np.array(all_t), np.array(all_a))]
    for row, frac in zip(table, stopped):
        row["stopped"] = frac
    cal = calibration(np.array(all_t), np.array(all_a), tolerance=args.tolerance or 0.1)
    print("| target | achieved mean | sd | MAD | stopped | n |\n|---|---|---|---|---|---|")
    for row in table:
        print(f"| {row['target']} | {row['mean']} | {row['sd']} | {row['mad']} | "
              f"{row['stopped']} | {row['n']} |")
    print(f"{names[0]}: MAD {cal['mad']:.4f}, Spearman {cal['spearman']:.3f}, within "
          f"{args.tolerance or 0.1}: {cal['within_tol']:.3f}")
    out = args.out or "sweep.csv"
    _write_csv(out, table)
    png = str(Path(out).with_suffix(".png"))
    _plot_calibration(png, policy, np.array(all_t), np.array(all_a), table)
    print(f"wrote {out} and {png}")
    return 0


def _plot_calibration(path, policy, targets, achieved, table) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    name = policy.names[0]
    fig, ax = plt.subplots(figsize=(5.5, 5), dpi=120)
    ax.scatter(targets + np.random.default_rng(0).normal(0, 0.004 * np.ptp(targets), len(targets)),
               achieved, s=4, alpha=0.25, label="compounds")
    ax.errorbar([r["target"] for r in table], [r["mean"] for r in table],
                yerr=[r["sd"] for r in table], fmt="o-", color="C1", label="mean ± sd")
    lo = min(np.nanmin(achieved), targets.min())
    hi = max(np.nanmax(achieved), targets.max())
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="achieved = target")
    q = policy.return_range().get(name, {})
    if q:
        ax.axhspan(q["p05"], q["p95"], color="grey", alpha=0.12, label="training p05-p95")
        ax.axhline(q["p50"], color="grey", lw=0.8)
    ax.set_xlabel(f"target {name}")
    ax.set_ylabel(f"achieved {name}")
    ax.set_title("molDT calibration")
    ax.legend(fontsize=8)
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = HfArgumentParser(GenerateArguments, description=__doc__.split("\n\n")[0],
                              formatter_class=HelpFormatter)
    try:
        (args,) = parser.parse_args_into_dataclasses(args=argv)
    except ValueError as err:
        return _fail(str(err).splitlines()[0])
    if args.num < 1 or args.batch_size < 1:
        return _fail("--num and --batch_size must be at least 1")
    if args.workers is not None and args.workers < 0:
        return _fail("--workers must be at least 0")
    try:
        policy = Policy.load(args.model)
    except SamplingError as err:
        hint = " (run train.py first)" if args.model == DEFAULT_MODEL else ""
        return _fail(f"{err}{hint}")
    cfg = SamplingConfig(temperature=args.temperature, top_k=args.top_k, top_p=args.top_p,
                         greedy=args.greedy, max_steps=args.max_steps, batch_size=args.batch_size,
                         seed=args.seed, start=args.start, guidance=args.guidance)
    try:
        check_config(cfg)
        if args.max_draws is not None and args.max_draws < 1:
            raise SamplingError(f"--max_draws must be at least 1, got {args.max_draws}")
        if args.tolerance is not None and not (np.isfinite(args.tolerance) and args.tolerance >= 0):
            raise SamplingError(f"--tolerance must be a number >= 0, got {args.tolerance}")
        outputs = [("--out", args.out), ("--sdf", args.sdf), ("--grid", args.grid)]
        if args.sweep:  # the sweep writes its table and a PNG beside it
            table = args.out or "sweep.csv"
            outputs = [("--out", table), ("--out (its plot)", str(Path(table).with_suffix(".png")))]
        for flag, path in outputs:  # before any work: a run must not end in a lost result
            reason = path and unwritable_reason(path)
            if reason:
                raise SamplingError(f"cannot write {flag} {path}: {reason}")
    except SamplingError as err:
        return _fail(str(err))
    training = load_training_molecules(args.model)
    workers = default_workers() if args.workers is None else args.workers
    scorer = Scorer(policy.objectives, workers=workers)
    try:
        if args.start:
            policy.start_actions(args.start)  # fail early, before any rollout
        if not policy.conditional:  # a prior: unconditional samples
            if args.target is not None or args.sweep or args.tolerance is not None:
                raise SamplingError(f"model {args.model} is a prior (no return input): it "
                                    "samples unconditionally; drop --target/--sweep/--tolerance")
            target = np.zeros(0)
        elif args.sweep:
            return _sweep(policy, args, cfg, scorer, training)
        elif args.target is None:
            print(_describe_range(policy))
            return 0
        else:
            target = parse_target(args.target, policy.names)
            msg = extrapolation_warning(policy, target)
            if msg:
                print(f"warning: {msg}", file=sys.stderr)
        results, drawn, rejected = _draw(policy, target, args, cfg, scorer)
    except (SamplingError, ScoringError, ValueError) as err:
        return _fail(str(err))
    finally:
        scorer.close()
    rows = _rows(policy, results, training)
    print(_summary(policy, results, training, drawn, rejected))
    if args.out:
        _write_csv(args.out, rows)
        print(f"wrote {args.out}")
    if args.sdf:
        _write_sdf(args.sdf, rows)
        print(f"wrote {args.sdf}")
    if args.grid and rows:
        _write_grid(args.grid, rows, policy.names)
        print(f"wrote {args.grid}")
    return 0


if __name__ == "__main__":
    run(main, "interrupted (no output file is left half-written)")

