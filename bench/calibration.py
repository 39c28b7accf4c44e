#!/usr/bin/env python
"""How reliable the sampling calibration is: how often its choice changes, by target scheme.

After training, ``train.py`` chooses a model's temperature and guidance weight by the
calibration error (mean |achieved - target|) of n rollouts, one per target
(``dt.generate.calibration.choose_sampling``; n is ``--calibrate_rollouts``). This benchmark repeats
that choice ``--draws`` times for each n of ``--sizes`` and each target scheme of
``--schemes``, with a new rollout seed on every draw:

- ``validation``: the returns of n validation molecules, a new seeded draw each time;
- ``sweep``: n targets evenly spaced from p05 to p95 of the validation returns (one
  objective), the same every time: only the rollouts change.

It prints, per scheme and n: the (T, w) chosen on every draw, how many draws agree with the
most common choice, and the mean and sd (over the draws that measured it) of each
setting's error. Errors are in the objective's units for one objective (return-sd units
for several).

    python bench/calibration.py --model runs/default --dataset data/default-traj
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dt.generate.calibration import (calibration_targets, choose_sampling,  # noqa: E402
                            realism_reference)
from dt.utils.cli import bar_options, machine_line  # noqa: E402
from dt.data.dataset import load_trajectories  # noqa: E402
from dt.generate.evaluation import sampled_targets  # noqa: E402
from dt.utils.files import write_text_atomic  # noqa: E402
from dt.generate.policy import Policy, SamplingError  # noqa: E402
from dt.mdp.scorer import Scorer, ScoringError, default_workers  # noqa: E402


SCHEMES = ("validation", "sweep")


def draw_targets(returns: np.ndarray, n: int, scheme: str, draw_seed: int) -> np.ndarray:
    """[n, K] calibration targets of ``scheme`` from validation ``returns`` [N, K]: "sweep"
    is what train.py uses (``calibration_targets``: evenly spaced for one objective),
    "validation" the returns of n drawn molecules (rows with a NaN skipped)."""
    if scheme == "sweep":
        return calibration_targets(returns, n, draw_seed)
    return sampled_targets(returns, n, draw_seed)


def one_draw(policy: Policy, targets: np.ndarray, seed: int, scorer: Scorer,
             unit: float, reference: dict | None = None) -> dict:
    """Choose (T, w) on ``targets`` with rollout seed ``seed``, as train.py does (realism
    checked against ``reference``); the errors of every pair tried, in objective units (x
    ``unit``)."""
    chosen = choose_sampling(policy, targets, seed=seed, scorer=scorer, reference=reference)
    temp, guide = chosen["temperature"], chosen["guidance"]
    errors = {f"T={p['temperature']:g}" + ("" if p["guidance"] is None else
                                           f",w={p['guidance']:g}"): p["mad"] * unit
              for p in chosen["grid"]}
    return {"seed": seed, "temperature": temp["best"],
            "guidance": None if guide is None else guide["best"], "errors": errors}


def summarise(draws: list[dict]) -> dict:
    choices = collections.Counter((d["temperature"], d["guidance"]) for d in draws)
    (mode, agree), = choices.most_common(1)
    keys = sorted({k for d in draws for k in d["errors"]})
    values = {k: [d["errors"][k] for d in draws if k in d["errors"]] for k in keys}
    spread = {k: float(np.std(v)) for k, v in values.items() if len(v) > 1}
    mean = {k: float(np.mean(v)) for k, v in values.items() if len(v) > 1}
    return {"mode": {"temperature": mode[0], "guidance": mode[1]}, "agree": agree,
            "draws": len(draws), "error_mean": mean, "error_sd": spread,
            "choices": [[d["temperature"], d["guidance"]] for d in draws]}


def measure(args, policy: Policy, returns: np.ndarray, schemes: list[str], sizes: list[int],
            unit: float, result: dict, smiles: list[str] | None = None) -> None:
    """Every scheme and size, ``args.draws`` choices each, into ``result["schemes"]``; the
    realism checks against the molecules ``smiles`` (with ``returns``) nearest the targets
    (none given: uniqueness only)."""
    with Scorer(policy.objectives, workers=default_workers()) as scorer:
        for scheme in schemes:
            result["schemes"][scheme] = {}
            for n in sizes:
                t0 = time.perf_counter()
                draws = []
                for i in tqdm(range(args.draws), desc=f"{scheme} n={n}",
                              disable=args.no_progress, **bar_options()):
                    seed = args.seed + i
                    targets = draw_targets(returns, n, scheme, 1000 + seed)
                    ref = realism_reference(smiles, returns, targets) if smiles else None
                    draws.append(one_draw(policy, targets, seed, scorer, unit, ref))
                s = summarise(draws)
                s["seconds_per_draw"] = (time.perf_counter() - t0) / args.draws
                result["schemes"][scheme][str(n)] = {**s, "per_draw": draws}
                print(f"{scheme} n={n}: choices (T, w) {s['choices']}; {s['agree']}/"
                      f"{s['draws']} agree on T={s['mode']['temperature']}, "
                      f"w={s['mode']['guidance']}; {s['seconds_per_draw']:.0f} s a draw")
                print("  error mean ± sd over draws: " + ", ".join(
                    f"{k} {s['error_mean'][k]:.4f} ± {v:.4f}"
                    for k, v in s["error_sd"].items()), flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="a trained, conditional checkpoint")
    ap.add_argument("--dataset", required=True, help="its trajectory dataset (validation "
                    "split used)")
    ap.add_argument("--sizes", default="64,256", help="comma-separated calibration sizes")
    ap.add_argument("--schemes", default=None, help="comma-separated target schemes: "
                    "validation (drawn molecules' returns), sweep (p05..p95; one objective). "
                    "Default: both for one objective, validation for several")
    ap.add_argument("--draws", type=int, default=5, help="draws per scheme and size")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="bench/out/calibration.json")
    ap.add_argument("--no_progress", action="store_true")
    args = ap.parse_args(argv)
    try:
        sizes = [int(s) for s in args.sizes.split(",")]
    except ValueError:
        sizes = []
    schemes = [x.strip() for x in (args.schemes or ",".join(SCHEMES)).split(",") if x.strip()]
    if not sizes or min(sizes) < 1 or args.draws < 1:
        print("error: --sizes needs positive integers and --draws at least 1", file=sys.stderr)
        return 2
    if not schemes or set(schemes) - set(SCHEMES):
        print(f"error: --schemes must be among {', '.join(SCHEMES)}", file=sys.stderr)
        return 2
    try:
        data = load_trajectories(args.dataset)
        policy = Policy.load(args.model)
    except (OSError, ValueError) as err:  # BuildError, SamplingError: already one line
        print(f"error: {err}", file=sys.stderr)
        return 2
    if data.validation is None or not len(data.validation):
        print(f"error: {args.dataset} has no validation split", file=sys.stderr)
        return 2
    if not policy.conditional or policy.objectives.measured().all():
        print(f"error: {args.model} has no computed objective to calibrate on (a prior, or "
              "measured objectives only)", file=sys.stderr)
        return 2
    returns = data.validation.returns.astype(np.float64)
    scale = np.asarray(policy.spec.return_scale, dtype=np.float64).reshape(-1)
    single = len(policy.names) == 1
    unit = float(scale[0]) if single else 1.0
    if not single and args.schemes is None:
        schemes = ["validation"]
    elif not single and "sweep" in schemes:
        print("error: the sweep scheme is for one objective", file=sys.stderr)
        return 2
    print(f"# calibration: {args.model} on {args.dataset} ({len(returns)} validation "
          f"molecules); schemes {schemes}, sizes {sizes}, {args.draws} draws each")
    result = {"model": args.model, "dataset": args.dataset, "machine": machine_line(),
              "units": "objective" if single else "return sd", "schemes": {}}
    try:
        measure(args, policy, returns, schemes, sizes, unit, result,
                list(data.validation.smiles))
    except (SamplingError, ScoringError, ValueError) as err:  # e.g. a model of other data
        print(f"error: {err}", file=sys.stderr)
        return 2
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(result, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
