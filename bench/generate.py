#!/usr/bin/env python
"""Generation throughput: molecules per second at batch 64 and 256.

    python bench/generate.py --model runs/default

(a) model time only: the KV-cached step (one new (R̂, s, a) step per call through the
    preallocated RolloutCache) against re-running the whole history at every step, as the
    usual Decision Transformer evaluation loops do; same model, same batch, same number of
    steps, random inputs. bench/ab_step.py times the cached step against another checkout
    (before/after a change of the model code).
(b) end to end: real closed-loop rollouts (grammar, masks, RDKit scoring, features), against
    the time RDKit scoring alone takes for the same distinct states (the bound: a rollout
    cannot be faster than scoring what it builds), for each scorer configuration in
    --workers: 0 scores in this process; N >= 1 scores in N worker processes, where rollouts
    run as two pipelined lanes, and the bound is the same N workers scoring every state in
    one batch. Compare across configurations too: the fastest bound is what the machine can
    score with all its cores.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from dt.utils.cli import bar_options, machine_line  # noqa: E402
from dt.mdp.scorer import Scorer  # noqa: E402
from dt.generate.policy import Policy  # noqa: E402
from dt.generate.config import GenerationConfig  # noqa: E402
from dt.generate.rollout import rollout  # noqa: E402


@torch.no_grad()
def model_only(model, batch: int, steps: int, mode: str, seed: int = 0) -> float:
    """Seconds to run `steps` steps of `batch` rollouts through the model alone; mode
    "static" (our preallocated cache, what rollouts use), "full" (the whole history,
    unpadded, re-run every step)
    or "padded" (the reference Decision Transformer evaluation loop, also in transformers'
    example: the last `context_steps` steps, padded to that length, re-run every step; they
    pad on the left, we on the right as our mask expects, which costs the same)."""
    cfg = model.config
    g = torch.Generator().manual_seed(seed)
    r = torch.randn(batch, steps, cfg.return_dim, generator=g)
    rr_in = (lambda t: r[:, t]) if cfg.return_dim else (lambda t: None)
    s = torch.randn(batch, steps, cfg.state_dim, generator=g)
    a = torch.randint(0, cfg.num_actions, (batch, steps), generator=g)
    t0 = time.perf_counter()
    past = model.new_cache(batch, steps) if mode == "static" else None
    for t in range(steps):
        ts = torch.full((batch,), t, dtype=torch.long)
        if mode == "static":
            model.generation_step(rr_in(t), s[:, t], a[:, t - 1] if t else None, ts, past)
        elif mode == "full":
            model(returns_to_go=r[:, :t + 1], states=s[:, :t + 1], actions=a[:, :t + 1],
                  timesteps=torch.arange(t + 1).expand(batch, -1)).logits[:, -1]
        else:  # padded to the context window (right padding: the model's mask convention)
            k = cfg.context_steps
            lo, n = max(0, t + 1 - k), min(t + 1, k)
            pad = k - n
            mask = torch.cat([torch.ones(batch, n), torch.zeros(batch, pad)], 1).long()
            rr = torch.cat([r[:, lo:t + 1], r.new_zeros(batch, pad, cfg.return_dim)], 1)
            ss = torch.cat([s[:, lo:t + 1], s.new_zeros(batch, pad, cfg.state_dim)], 1)
            aa = torch.cat([a[:, lo:t + 1], a.new_zeros(batch, pad)], 1)
            ts = torch.cat([torch.arange(lo, t + 1), torch.zeros(pad, dtype=torch.long)])
            model(returns_to_go=rr, states=ss, actions=aa, timesteps=ts.expand(batch, -1),
                  attention_mask=mask).logits[:, n - 1]
    return time.perf_counter() - t0


def distinct_states(policy: Policy, results) -> tuple[list, list[str]]:
    """Mol objects and canonical SMILES of every distinct state the rollouts scored,
    replayed from their actions."""
    keys, mols, seen = [], [], set()
    for r in results:
        state = policy.grammar.new_state()
        for act in r.actions:
            if policy.grammar.apply(state, act) and state.smiles() not in seen:
                seen.add(state.smiles())
                keys.append(state.smiles())
                mols.append(state.mol())
    return mols, keys


def end_to_end(policy: Policy, batch: int, target: np.ndarray, seed: int, repeats: int,
               workers: int) -> dict:
    """Real rollouts against scoring alone of every distinct state they scored, both with a
    scorer of ``workers`` processes (0: in this process). Each repeat times one of each back
    to back, with fresh (empty) scoring caches and the workers already started, so that the
    ratio is taken under the same machine load; the median ratio is reported."""
    cfg = GenerationConfig(batch_size=batch, seed=seed)
    targets = np.tile(target, (batch, 1))
    with Scorer(policy.objectives, workers=workers) as warm:  # first-call costs of torch, RDKit
        rollout(policy, np.tile(target, (8, 1)), GenerationConfig(batch_size=8, seed=seed + 1), warm)
    t_e2e, t_score, mols = [], [], None
    for _ in range(repeats):
        with Scorer(policy.objectives, workers=workers) as scorer:
            scorer.start()
            t0 = time.perf_counter()
            res = rollout(policy, targets, cfg, scorer)  # seeded: the same rollouts each time
            t_e2e.append(time.perf_counter() - t0)
        if mols is None:
            mols, keys = distinct_states(policy, res)
        with Scorer(policy.objectives, workers=workers) as fresh:
            fresh.start()
            t0 = time.perf_counter()
            fresh.score_mols(mols, keys)  # one batch (one part per worker): the cheapest way
            t_score.append(time.perf_counter() - t0)
    ratios = np.array(t_score) / np.array(t_e2e)
    return {"e2e_s": min(t_e2e), "scoring_s": min(t_score), "states": len(keys),
            "mol_per_s": batch / min(t_e2e), "bound_mol_per_s": batch / min(t_score),
            "fraction_of_bound": float(np.median(ratios)),
            "fraction_runs": ratios.round(3).tolist(),
            "stopped": float(np.mean([r.stopped for r in res]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="runs/default")
    ap.add_argument("--batches", default="64,256")
    ap.add_argument("--steps", type=int, default=40, help="steps per rollout for (a)")
    ap.add_argument("--target", type=float, nargs="*", default=None,
                    help="target per objective for (b); default: the training median")
    ap.add_argument("--workers", default="0,1",
                    help="scoring worker counts for (b), comma-separated (0: score in this "
                         "process; 1 or more: pipelined lanes, see dt.generate.rollout)")
    ap.add_argument("--skip_model", action="store_true", help="only (b)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3, help="best of N runs of each timing")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    policy = Policy.load(args.model)
    model = policy.model
    target = (np.array(args.target) if args.target else
              np.array([policy.return_range()[n]["p50"] for n in policy.names]))
    out = {"machine": machine_line(),
           "model": args.model, "layout": model.config.token_layout,
           "hidden": model.config.hidden_size, "layers": model.config.n_layer, "runs": {}}
    workers = [int(x) for x in args.workers.split(",")]
    batches = [int(x) for x in args.batches.split(",")]
    # one bar over the measurements, advanced between them (each times itself inside)
    bar = tqdm(total=len(batches) * ((0 if args.skip_model else 1) + len(workers)),
               desc="generate bench", unit="run", **bar_options())
    for b in batches:
        run: dict = {"e2e": {}}
        if not args.skip_model:
            modes = ("static", "full", "padded")
            for mode in modes:
                model_only(model, b, 3, mode)  # warm-up
            # best of `repeats`, the modes interleaved so that machine noise hits all alike
            times = {m: [] for m in modes}
            for _ in range(args.repeats):
                for mode in modes:
                    times[mode].append(model_only(model, b, args.steps, mode))
            t = {m: min(v) for m, v in times.items()}
            run.update({**{f"model_{m}_mol_per_s": b / t[m] for m in modes},
                        "speedup_vs_full": t["full"] / t["static"],
                        "speedup_vs_padded": t["padded"] / t["static"]})
            bar.update()
        for w in workers:
            run["e2e"][w] = end_to_end(policy, b, target, args.seed, args.repeats, w)
            bar.update()
        out["runs"][b] = run
    bar.close()
    print(f"machine: {out['machine']}; model {args.model} ({out['layout']}, "
          f"{out['layers']}x{out['hidden']}); (a) {args.steps} steps per rollout\n")
    print("(a) model only, molecules/s; speed-up of the static cache over each baseline\n")
    if args.skip_model:
        print("(skipped)")
    print("| batch | static cache | whole history, unpadded | history padded to "
          "context (reference DT loop) | vs unpadded | vs padded |")
    print("|---|---|---|---|---|---|")
    for b, r in (() if args.skip_model else out["runs"].items()):
        print(f"| {b} | {r['model_static_mol_per_s']:.1f} | "
              f"{r['model_full_mol_per_s']:.1f} | {r['model_padded_mol_per_s']:.1f} | "
              f"{r['speedup_vs_full']:.1f}x | {r['speedup_vs_padded']:.1f}x |")
    print("\n(b) end to end (closed-loop rollouts, RDKit scoring after every edit)\n")
    print("| batch | scoring workers | end-to-end mol/s (best run) "
          "| scoring-only bound mol/s (best run, same scorer) | fraction of bound (median of runs) "
          "| fraction, each run | distinct states | stopped |")
    print("|---|---|---|---|---|---|---|---|")
    for b, run in out["runs"].items():
        for w, r in run["e2e"].items():
            print(f"| {b} | {w} | {r['mol_per_s']:.1f} | {r['bound_mol_per_s']:.1f} | "
                  f"{r['fraction_of_bound']:.2f} | "
                  f"{', '.join(f'{x:.2f}' for x in r['fraction_runs'])} "
                  f"| {r['states']} | {r['stopped']:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
