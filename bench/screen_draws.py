#!/usr/bin/env python
"""The surrogate screen's draws side by side: one draw of k candidates against further draws
where the kept one is predicted far, at equal rollouts, on one pool of candidates.

    python bench/screen_draws.py --model runs/quality-keep/qed-dt-5e9b48c9df \
        --dataset bench/out/quality-work/datasets/qed-cf82028754 \
        --tolerances 0.1,0.2,0.3,0.5 --json bench/out/screen-draws-qed.json

Every request of the quality benchmark's sweep (``dt.generate.evaluation``'s target levels,
``--per_target`` requests each, seed ``--seed``) gets ``--pool`` candidates, drawn once at the
screen's sampling (``dt.generate.rollout.screen_sampling``). Each setting then runs the real screen
(``dt.generate.rollout.screen``) with candidates served from that pool in order, so the settings
differ only in how many of a request's candidates they look at and which one they keep:

* ``k N``: one draw of the first N candidates of every request (N = k, 2k, ... up to the
  pool);
* ``tol X``: draws of k, another k for a request whose kept candidate is predicted farther
  than X training sd from its target, up to the pool.

Each setting runs at each weight u of ``--uncertainties`` (``--screen_uncertainty``: the
surrogate's spread in the screen's distance; ``u 0`` the predictions alone). With
``--descriptor_weight s`` the surrogate is refitted from the dataset with that weight of its
descriptors' linear part (``dt.surrogates.kernel.KernelConfig``; 0: the MinMax kernel alone) instead of
the model's own, so that two surrogates can be compared on the same pool.

The pool's candidates come from other random streams than ``generate.py``'s own draws, so a
row matches ``bench/sampling.py``'s figures up to sampling noise, not exactly. Printed: the
rollouts a compound, MAD and Spearman per objective and novelty (``dt.generate.evaluation.evaluate_set``).
Nothing is trained; the model is read only.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from dt.utils.cli import machine_line  # noqa: E402
from dt.data.dataset import load_trajectories  # noqa: E402
from dt.generate.evaluation import TOLERANCE, evaluate_set, prepare_screen, target_levels  # noqa: E402
from dt.utils.files import write_text_atomic  # noqa: E402
from dt.surrogates.kernel import KernelConfig  # noqa: E402
from dt.generate.policy import Policy  # noqa: E402
from dt.generate.report import fmt, json_safe, markdown  # noqa: E402
from dt.generate.config import GenerationConfig  # noqa: E402
from dt.generate.config import DEFAULT_RERANK  # noqa: E402
from dt.generate.rollout import Rollout, rollout, sampling_at, screen  # noqa: E402
from dt.mdp.scorer import Scorer, default_workers  # noqa: E402
from dt.surrogates.surrogate import fit_for_screen, r2_text  # noqa: E402


def parse_numbers(text: str, flag: str) -> list[float]:
    """"0.1,0.3" as [0.1, 0.3]; ValueError (one line, naming ``flag``) for a value that is
    not a number >= 0, or for none at all."""
    try:
        out = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ValueError(f"{flag}: {text!r} is not comma-separated numbers") from None
    if not out or any(not t >= 0 for t in out):
        raise ValueError(f"{flag} must be numbers >= 0, got {text!r}")
    return out


def pooled_draw(pool: list[Rollout], n: int, size: int, k: int):
    """A ``draw`` for :func:`dt.generate.rollout.screen` that serves each of ``n`` requests the next
    k of its ``size`` pooled candidates (request i's are ``pool[i size:(i + 1) size]``)."""
    served = np.zeros(n, dtype=np.int64)

    def draw(rows: np.ndarray) -> list[Rollout]:
        out: list[Rollout] = []
        for i in rows:
            lo = i * size + served[i]
            out += [replace(r) for r in pool[lo:lo + k]]  # copies: the screen marks them
            served[i] += k
        return out
    return draw


def spread_quarters(policy: Policy, pool: list[Rollout]) -> dict[str, dict]:
    """How the surrogate errs on the pool: for each objective, its mean |prediction −
    achieved| ("all_mae") and mean prediction − achieved ("mean_error") over the candidates,
    and, with the candidates split into quarters by the predicted sd, each quarter's mean
    |error| and largest sd. {name: {"all_mae", "mean_error", "mae": [4], "upper": [4]}}; a
    measured objective (no achieved value) is left out."""
    pred, sd = policy.surrogate.predict([r.smiles for r in pool])  # [P, K]
    achieved = np.stack([r.achieved for r in pool])  # [P, K]
    out = {}
    for j, name in enumerate(policy.names):
        ok = np.isfinite(pred[:, j]) & np.isfinite(sd[:, j]) & np.isfinite(achieved[:, j])
        if ok.sum() < 4:
            continue
        order = np.argsort(sd[ok, j], kind="stable")
        signed = (pred[ok, j] - achieved[ok, j])[order]
        err = np.abs(signed)
        parts = np.array_split(np.arange(len(order)), 4)
        out[name] = {"all_mae": float(err.mean()), "mean_error": float(signed.mean()),
                     "mae": [float(err[q].mean()) for q in parts],
                     "upper": [float(sd[ok, j][order][q[-1]]) for q in parts]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="a trained, conditional checkpoint")
    ap.add_argument("--dataset", required=True, help="the dataset it was trained on")
    ap.add_argument("--k", type=int, default=DEFAULT_RERANK, help="candidates a draw")
    ap.add_argument("--pool", type=int, default=4 * DEFAULT_RERANK,
                    help="candidates drawn once for every request (a multiple of --k)")
    ap.add_argument("--tolerances", default="0.1,0.2,0.3,0.5",
                    help="the screen's tolerances to compare, training sd")
    ap.add_argument("--uncertainties", default="0,1",
                    help="the screen's uncertainty weights to compare (--screen_uncertainty)")
    ap.add_argument("--targets", type=int, default=7, help="target levels (as bench/quality.py)")
    ap.add_argument("--per_target", type=int, default=64, help="requests per target")
    ap.add_argument("--descriptor_weight", type=float, default=None,
                    help="refit the surrogate from the dataset with this weight of its "
                         "descriptors (0: the MinMax kernel alone); default: the model's own")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    try:
        tolerances = parse_numbers(args.tolerances, "--tolerances")
        weights = parse_numbers(args.uncertainties, "--uncertainties")
        if args.k < 2 or args.pool < args.k or args.pool % args.k:
            raise ValueError(f"--k must be at least 2 and --pool a multiple of it, got k "
                             f"{args.k}, pool {args.pool}")
        if args.targets < 1 or args.per_target < 1:
            raise ValueError("--targets and --per_target must be at least 1")
        if args.descriptor_weight is not None and not args.descriptor_weight >= 0:
            raise ValueError(f"--descriptor_weight must be >= 0, got {args.descriptor_weight}")
        data = load_trajectories(args.dataset)
        policy = Policy.load(args.model)
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    names, signs = policy.names, policy.objectives.signs()
    if not names:
        print(f"error: {args.model} is a prior: it has no objective to target", file=sys.stderr)
        return 2
    try:
        if args.descriptor_weight is not None:
            policy.surrogate = fit_for_screen(
                data, names, KernelConfig(descriptor_weight=args.descriptor_weight))
            print(f"surrogate refitted from {args.dataset} with descriptor weight "
                  f"{args.descriptor_weight:g}: {r2_text(policy.surrogate.validation)}")
        for line in prepare_screen(policy, data, args.seed):
            print(f"{line} ({args.dataset})")
    except ValueError as err:
        print(f"error: {args.dataset}: {err}", file=sys.stderr)
        return 2
    levels, how = target_levels(data, args.targets, args.seed)
    targets = np.repeat(levels, args.per_target, axis=0)  # [N, K]
    n = len(targets)
    t, w = sampling_at(policy, GenerationConfig(rerank=args.k, seed=args.seed))
    print(f"{args.model}: {n} requests ({how}), {args.pool} candidates each at T {t:g}, "
          f"w {fmt(w)}", flush=True)
    tolerance = {m: TOLERANCE.get(m, math.nan) for m in names}
    rows = []
    try:
        with Scorer(policy.objectives, workers=default_workers()) as scorer:
            pool = rollout(policy, np.repeat(targets, args.pool, axis=0),
                           GenerationConfig(seed=args.seed, temperature=t, guidance=w), scorer,
                           progress=True)
    except ValueError as err:  # SamplingError, ScoringError
        print(f"error: {err}", file=sys.stderr)
        return 2
    spread = spread_quarters(policy, pool)
    for name, q in spread.items():
        print(f"{name}: the surrogate's mean |error| on the pool {q['all_mae']:.3g}, mean error "
              f"(predicted - achieved) {q['mean_error']:+.3g}")
        print(f"{name}: the surrogate's mean |error| on the pool by quarter of its spread, "
              f"lowest first: " + " / ".join(f"{e:.3g} (sd up to {top:.3g})"
                                             for e, top in zip(q["mae"], q["upper"])))
    draws = ([(f"k {m}", GenerationConfig(rerank=m, screen_draws=1))
              for m in range(args.k, args.pool + 1, args.k)]
             + [(f"tol {t:g}", GenerationConfig(rerank=args.k, screen_tolerance=t,
                                              screen_draws=args.pool // args.k))
                for t in tolerances])
    settings = [(f"{label} u {u:g}", replace(cfg, screen_uncertainty=u))
                for u in weights for label, cfg in draws]  # every draw setting at every weight
    for label, cfg in settings:
        kept = screen(policy, targets, cfg, pooled_draw(pool, n, args.pool, cfg.rerank))
        smiles = [r.smiles for r in kept]
        m = evaluate_set(smiles, np.stack([r.achieved for r in kept]), names, signs,
                         targets=targets, training=policy.training, tolerance=tolerance,
                         seed=args.seed)
        rows.append({"setting": label, "k": cfg.rerank, "draws": cfg.screen_draws,
                     "tolerance": None if cfg.screen_draws == 1 else cfg.screen_tolerance,
                     "uncertainty": cfg.screen_uncertainty,
                     "rollouts_a_compound": float(np.mean([r.candidates for r in kept])),
                     **{key: m[key] for key in ("uniqueness", "novelty", "pass_all", "sa_mean")},
                     "objectives": m["objectives"]})
        print(f"{label}: {rows[-1]['rollouts_a_compound']:.2f} rollouts a compound, " + ", ".join(
            f"{o} MAD {fmt(v['mad'])} Spearman {fmt(v['spearman'])}"
            for o, v in m["objectives"].items()), flush=True)
    print(markdown(["setting", "rollouts a compound", "MAD", "Spearman", "PAINS+Brenk",
                    "novelty"],
                   [[r["setting"], fmt(r["rollouts_a_compound"], 2),
                     " / ".join(fmt(r["objectives"][o]["mad"]) for o in names),
                     " / ".join(fmt(r["objectives"][o]["spearman"]) for o in names),
                     r["pass_all"], r["novelty"]] for r in rows]))
    if args.json:
        write_text_atomic(args.json, json.dumps(json_safe(
            {"model": args.model, "dataset": args.dataset, "targets": how, "pool": args.pool,
             "descriptor_weight": args.descriptor_weight,
             "k": args.k, "seed": args.seed, "temperature": t, "guidance": w,
             "machine": machine_line(), "spread_quarters": spread, "rows": rows}), indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
