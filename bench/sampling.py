#!/usr/bin/env python
"""Sampling settings side by side on one trained model: the quality benchmark's sweep.

    python bench/sampling.py --model runs/quality-keep/qed-dt-5e9b48c9df \
        --dataset bench/out/quality-work/datasets/qed-cf82028754 \
        --settings 0.5:1:2,1.0:0.8:2,1.0:0.95:2 --json bench/out/sampling-qed.json

Each setting is ``T:top_p:w``, ``T:top_p:w:k`` or ``T:top_p:w:k:prefers`` (T or w ``-``:
the model's calibrated value, or with the screen its default, ``screen_sampling``; k: ``--rerank``, each compound the best of k candidates by the
surrogate screen, :mod:`dt.surrogates.surrogate`; default 1; ``KxD``: at most D draws of K candidates,
``--screen_draws``, a plain K the default; prefers: the screen's ``--screen_prefers``
with ``+`` for the comma, e.g. ``limits+novel`` or ``none``; default generate.py's).
``--screen_tolerance`` and ``--screen_uncertainty`` apply to every setting. A model
without a surrogate gets one fitted in memory from ``--dataset`` as train.py fits it, and one
without a record of its corpus's alerts gets one from the dataset (nothing is written). Every setting rolls
the model out on the same targets as ``bench/quality.py``'s DT row (``dt.generate.evaluation``'s
target levels of the dataset, ``--per_target`` rollouts each, rollout seed ``--seed``) and
is scored as that row is (``dt.generate.evaluation.evaluate_set``): calibration MAD and Spearman per
objective, SA, PAINS+Brenk, rings of 8+ atoms, uniqueness, novelty against the model's own
record, and FCD against ``--fcd_reference`` MOSES test molecules (0: skipped); with
``--alerts N``, the N most frequent PAINS/Brenk alerts too. Beside them
it prints the realism of the training molecules nearest the targets (the benchmark's "data
at the targets" row). With seed 0
and the defaults, the setting of the model's calibrated T and w reproduces the benchmark's
DT row. Nothing is trained; the model is read only.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from dt.chem import metrics# noqa: E402
from dt.utils.cli import bar_options, machine_line  # noqa: E402
from dt.data.limits import parse_preferences  # noqa: E402
from dt.data.corpus import sample_smiles  # noqa: E402
from dt.data.dataset import load_trajectories  # noqa: E402
from dt.generate.evaluation import (TOLERANCE, data_at_targets, evaluate_set,  # noqa: E402
                           prepare_screen, run_policy, target_levels, training_reference)
from dt.utils.files import write_text_atomic  # noqa: E402
from dt.generate.policy import Policy  # noqa: E402
from dt.generate.report import fmt, json_safe, markdown  # noqa: E402
from dt.generate.config import GenerationConfig  # noqa: E402
from dt.generate.config import (DEFAULT_PREFERENCES, DEFAULT_SCREEN_DRAWS,  # noqa: E402
                                DEFAULT_SCREEN_TOLERANCE, DEFAULT_SCREEN_UNCERTAINTY)
from dt.generate.rollout import sampling_at  # noqa: E402
from dt.mdp.scorer import Scorer, default_workers  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def parse_settings(text: str) -> list[tuple[float | None, float, float | None, int, int, str]]:
    """``T:top_p:w[:k[xD][:prefers]],...`` as [(T or None, top_p, w or None, k, draws,
    prefers)] (None: ``-``, the model's calibrated value; draws: at most D draws of k
    candidates, default generate.py's; prefers as ``--screen_prefers`` takes it); ValueError
    (one line) when malformed."""
    out = []
    for item in (s.strip() for s in text.split(",") if s.strip()):
        parts = item.split(":")
        if len(parts) not in (3, 4, 5):
            raise ValueError(f"--settings: {item!r} is not T:top_p:w[:k[:prefers]]")
        try:
            t = None if parts[0] == "-" else float(parts[0])
            p = float(parts[1])
            w = None if parts[2] == "-" else float(parts[2])
            k_text, _, d_text = (parts[3] if len(parts) >= 4 else "1").partition("x")
            k = int(k_text)
            draws = int(d_text) if d_text else DEFAULT_SCREEN_DRAWS
        except ValueError:
            raise ValueError(f"--settings: {item!r} is not T:top_p:w[:k[:prefers]] (numbers, "
                             "T and w may be -, k a whole number or KxD)")
        prefers = parts[4].replace("+", ",") if len(parts) == 5 else DEFAULT_PREFERENCES
        parse_preferences(prefers)  # LimitsError (a ValueError): one line
        out.append((t, p, w, k, draws, prefers))
    if not out:
        raise ValueError("--settings: no setting given")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="a trained, conditional checkpoint")
    ap.add_argument("--dataset", required=True, help="the dataset it was trained on")
    ap.add_argument("--settings", required=True, help="comma-separated T:top_p:w")
    ap.add_argument("--targets", type=int, default=7, help="target levels (as bench/quality.py)")
    ap.add_argument("--per_target", type=int, default=64, help="rollouts per target")
    ap.add_argument("--fcd_reference", type=int, default=0,
                    help="MOSES test molecules for the FCD (0: no FCD)")
    ap.add_argument("--test_corpus", default=str(ROOT.parent / "shared/data/moses_test.csv.gz"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--screen_tolerance", type=float, default=DEFAULT_SCREEN_TOLERANCE,
                    help="as generate.py's, for every screened setting")
    ap.add_argument("--screen_uncertainty", type=float, default=DEFAULT_SCREEN_UNCERTAINTY,
                    help="as generate.py's, for every screened setting")
    ap.add_argument("--alerts", type=int, default=0,
                    help="also list each setting's N most frequent PAINS/Brenk alerts beside "
                         "their share in the data at the targets (0: none)")
    args = ap.parse_args(argv)
    try:
        settings = parse_settings(args.settings)
        if args.targets < 1 or args.per_target < 1:
            raise ValueError("--targets and --per_target must be at least 1")
        if args.alerts < 0:
            raise ValueError(f"--alerts must be at least 0, got {args.alerts}")
        data = load_trajectories(args.dataset)
        policy = Policy.load(args.model)
        fcd_ref = (metrics.fcd_reference(sample_smiles(args.test_corpus, args.fcd_reference,
                                                       args.seed))
                   if args.fcd_reference > 0 else None)
    except (OSError, ValueError) as err:  # BuildError, SamplingError: already one line
        print(f"error: {err}", file=sys.stderr)
        return 2
    names, signs = policy.names, policy.objectives.signs()
    if not names:
        print(f"error: {args.model} is a prior: it has no objective to target", file=sys.stderr)
        return 2
    levels, how = target_levels(data, args.targets, args.seed)
    targets = np.repeat(levels, args.per_target, axis=0)  # [T * per_target, K]
    # the benchmark's reference: the same seeded draw of training molecules
    reference = training_reference(data.train.smiles, np.random.default_rng(args.seed),
                                   args.seed)
    # what real molecules give at these targets: the training molecules nearest each
    near_smiles = data_at_targets(data.train.smiles, data.train.returns, levels,
                                  args.per_target)["smiles"]
    near = metrics.drift_profile(near_smiles, max_molecules=None)
    near_alerts = metrics.alert_frequencies(near_smiles) if args.alerts else {}
    training = policy.training
    if any(k > 1 for *_, k, _, _ in settings):
        try:
            for line in prepare_screen(policy, data, args.seed):
                print(f"{line} ({args.dataset})")
        except ValueError as err:
            print(f"error: {args.dataset}: {err}", file=sys.stderr)
            return 2
    tolerance = {n: TOLERANCE.get(n, math.nan) for n in names}  # NaN: no within-tol
    print(f"{args.model}: {len(targets)} rollouts a setting ({how}); calibrated T "
          f"{policy.default_temperature}, w {policy.default_guidance}", flush=True)
    rows = []
    # one bar over the settings, advanced between them (run_policy times each inside)
    bar = tqdm(total=len(settings), desc="sampling settings", unit="setting", **bar_options())
    try:
        with Scorer(policy.objectives, workers=default_workers()) as scorer:
            for t, p, w, k, draws, prefers in settings:
                kw = {"top_p": p, "rerank": k, "screen_prefers": prefers,
                      "screen_draws": draws, "screen_tolerance": args.screen_tolerance,
                      "screen_uncertainty": args.screen_uncertainty,
                      **({"temperature": t} if t is not None else {}),
                      **({"guidance": w} if w is not None else {})}
                # "-": the model's calibrated value, or with the screen the screen's default
                t, w = sampling_at(policy, GenerationConfig(**kw))
                r = run_policy(policy, targets, scorer, args.seed, **kw)
                m = evaluate_set(r["smiles"], r["achieved"], names, signs, targets=targets,
                                 stopped=r["stopped"], training=training, reference=reference,
                                 tolerance=tolerance, seed=args.seed, fcd_ref=fcd_ref)
                rows.append({"temperature": t, "top_p": p, "rerank": k,
                             "prefers": prefers if k > 1 else None,
                             "draws": draws if k > 1 else 1,
                             "tolerance": args.screen_tolerance if k > 1 else None,
                             "uncertainty": args.screen_uncertainty if k > 1 else None,
                             "rollouts_a_compound": float(np.mean(r["candidates"])),
                             "guidance": w,
                             "rollout_s": r["seconds"], **m})
                if args.alerts:
                    rows[-1]["alerts"] = metrics.alert_frequencies(r["smiles"])
                bar.write(f"T {t:g}, top-p {p:g}, w {fmt(rows[-1]['guidance'])}, k {_k(rows[-1])}"
                          f"{_prefers(rows[-1])} ({rows[-1]['rollouts_a_compound']:.2f} rollouts a "
                          "compound): " + ", ".join(
                    f"{n} MAD {fmt(o['mad'])} Spearman {fmt(o['spearman'])}"
                    for n, o in m["objectives"].items()))
                sys.stdout.flush()
                bar.update()
    except ValueError as err:  # SamplingError, ScoringError
        bar.close()
        print(f"error: {err}", file=sys.stderr)
        return 2
    finally:
        bar.close()
    print(table(rows, names))
    if args.alerts:
        print(alerts_table(rows, near_alerts, args.alerts))
    print(f"data at the targets: SA {fmt(near['sa_mean'], 2)}, PAINS+Brenk "
          f"{fmt(near['pass_all'])}, ring 8+ {100 * near['ring8_fraction']:.1f}%; training "
          f"molecules: SA {fmt(reference['sa_mean'], 2)}, PAINS+Brenk "
          f"{fmt(reference['pass_all'])}")
    out = {"model": args.model, "dataset": args.dataset, "targets": how,
           "per_target": args.per_target, "seed": args.seed, "machine": machine_line(),
           "reference": reference, "at_targets": near, "rows": rows,
           **({"at_targets_alerts": near_alerts} if args.alerts else {})}
    path = Path(args.json or ROOT / "bench" / "out" / "sampling.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(json_safe(out), indent=1))
    print(f"wrote {path}")
    return 0


def _prefers(row: dict) -> str:
    """", prefers limits,novel" for a screened row's label ("" without the screen)."""
    return f", prefers {row['prefers']}" if row.get("prefers") else ""


def _k(row: dict) -> str:
    """A row's k: "8", or "8x4" with at most 4 draws of 8."""
    k, draws = row.get("rerank", 1), row.get("draws", 1)
    return f"{k}x{draws}" if k > 1 and draws > 1 else str(k)


def table(rows: list[dict], names: list[str]) -> str:
    """One markdown row per setting."""
    def pct(v) -> str:
        return "—" if v is None or not math.isfinite(v) else f"{100 * v:.1f}%"
    return markdown(
        ["T", "top-p", "w", "k", "prefers", "rollouts a compound", "MAD", "Spearman", "SA",
         "PAINS+Brenk", "ring 8+", "FCD", "uniqueness", "novelty"],
        [[f"{r['temperature']:g}", f"{r['top_p']:g}", fmt(r["guidance"], 1), _k(r),
          r.get("prefers") or "—", fmt(r.get("rollouts_a_compound"), 2),
          " / ".join(fmt(r["objectives"][n]["mad"]) for n in names),
          " / ".join(fmt(r["objectives"][n]["spearman"], 2) for n in names),
          fmt(r["sa_mean"], 2), r["pass_all"], pct(r["ring8_fraction"]), r["fcd"],
          r["uniqueness"], r["novelty"]] for r in rows])


def alerts_table(rows: list[dict], near: dict[str, float], n: int) -> str:
    """The ``n`` alerts most frequent over the settings' compounds (by their largest share),
    one markdown row each: the share of every setting's compounds, then of the data at the
    targets (``near``)."""
    peak: dict[str, float] = {}
    for r in rows:
        for a, f in r["alerts"].items():
            peak[a] = max(peak.get(a, 0.0), f)
    top = sorted(peak, key=lambda a: (-peak[a], a))[:n]
    labels = [f"T {r['temperature']:g}, k {_k(r)}{_prefers(r)}" for r in rows]
    return markdown(["alert", *labels, "data at the targets"],
                    [[a, *(f"{100 * r['alerts'].get(a, 0.0):.1f}%" for r in rows),
                      f"{100 * near.get(a, 0.0):.1f}%"] for a in top])


if __name__ == "__main__":
    sys.exit(main())
