#!/usr/bin/env python
"""Generation throughput: molecules per second at batch 64 and 256.

    python bench/generate.py --model runs/default

(a) model time only: the KV-cached step (one new (R̂, s, a) step per call) against
    re-running the whole history at every step, as the usual Decision Transformer
    evaluation loops do; same model, same batch, same number of steps, random inputs.
(b) end to end: real closed-loop rollouts (grammar, masks, RDKit scoring, features), against
    the time RDKit scoring alone takes for the same distinct states (the bound: a rollout
    cannot be faster than scoring what it builds).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from dt.objectives import Scorer  # noqa: E402
from dt.sampling import Policy, SamplingConfig, rollout  # noqa: E402


@torch.no_grad()
def model_only(model, batch: int, steps: int, cached: bool, seed: int = 0) -> float:
    """Seconds to run `steps` steps of `batch` rollouts through the model alone."""
    cfg = model.config
    g = torch.Generator().manual_seed(seed)
    r = torch.randn(batch, steps, cfg.return_dim, generator=g)
    s = torch.randn(batch, steps, cfg.state_dim, generator=g)
    a = torch.randint(0, cfg.num_actions, (batch, steps), generator=g)
    t0 = time.perf_counter()
    past = None
    for t in range(steps):
        ts = torch.full((batch,), t, dtype=torch.long)
        if cached:
            _, past = model.generation_step(r[:, t], s[:, t], a[:, t - 1] if t else None, ts, past)
        else:
            model(returns_to_go=r[:, :t + 1], states=s[:, :t + 1], actions=a[:, :t + 1],
                  timesteps=torch.arange(t + 1).expand(batch, -1)).logits[:, -1]
    return time.perf_counter() - t0


def end_to_end(policy: Policy, batch: int, target: np.ndarray, seed: int) -> dict:
    """Real rollouts, then scoring alone of every distinct state they scored."""
    scorer = Scorer(policy.objectives)
    cfg = SamplingConfig(batch_size=batch, seed=seed)
    t0 = time.perf_counter()
    res = rollout(policy, np.tile(target, (batch, 1)), cfg, scorer)
    t_e2e = time.perf_counter() - t0
    # Every distinct canonical state the rollouts scored, replayed from their actions.
    keys, mols = [], []
    seen = set()
    for r in res:
        state = policy.grammar.new_state()
        for act in r.actions:
            if policy.grammar.apply(state, act) and state.smiles() not in seen:
                seen.add(state.smiles())
                keys.append(state.smiles())
                mols.append(state.mol())
    fresh = Scorer(policy.objectives)
    t0 = time.perf_counter()
    for m, k in zip(mols, keys):
        fresh.score_mols([m], [k])
    t_score = time.perf_counter() - t0
    return {"e2e_s": t_e2e, "scoring_s": t_score, "states": len(keys),
            "mol_per_s": batch / t_e2e, "bound_mol_per_s": batch / t_score,
            "fraction_of_bound": t_score / t_e2e,
            "stopped": float(np.mean([r.stopped for r in res]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="runs/default")
    ap.add_argument("--batches", default="64,256")
    ap.add_argument("--steps", type=int, default=40, help="steps per rollout for (a)")
    ap.add_argument("--target", type=float, nargs="*", default=None,
                    help="target per objective for (b); default: the training median")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    policy = Policy.load(args.model)
    model = policy.model
    target = (np.array(args.target) if args.target else
              np.array([policy.return_range()[n]["p50"] for n in policy.names]))
    out = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
                      f"torch {torch.__version__}, {args.threads} threads",
           "model": args.model, "layout": model.config.token_layout,
           "hidden": model.config.hidden_size, "layers": model.config.n_layer, "runs": {}}
    for b in [int(x) for x in args.batches.split(",")]:
        model_only(model, b, 3, True)  # warm-up
        t_cached = model_only(model, b, args.steps, True)
        t_full = model_only(model, b, args.steps, False)
        e2e = end_to_end(policy, b, target, args.seed)
        out["runs"][b] = {"model_cached_mol_per_s": b / t_cached, "model_full_mol_per_s": b / t_full,
                          "cache_speedup": t_full / t_cached, **e2e}
    print(f"machine: {out['machine']}; model {args.model} ({out['layout']}, "
          f"{out['layers']}x{out['hidden']}); (a) {args.steps} steps per rollout\n")
    print("| batch | (a) cached mol/s | (a) full-history mol/s | speed-up | (b) end-to-end mol/s "
          "| scoring-only bound mol/s | fraction of bound | stopped |")
    print("|---|---|---|---|---|---|---|---|")
    for b, r in out["runs"].items():
        print(f"| {b} | {r['model_cached_mol_per_s']:.1f} | {r['model_full_mol_per_s']:.1f} | "
              f"{r['cache_speedup']:.1f}x | {r['mol_per_s']:.1f} | {r['bound_mol_per_s']:.1f} | "
              f"{r['fraction_of_bound']:.2f} | {r['stopped']:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
