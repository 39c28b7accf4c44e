#!/usr/bin/env python
"""The cached generation step of this checkout against another one, side by side.

    git worktree add /tmp/before <commit>
    python bench/ab_step.py --other /tmp/before

Times ``generation_step`` through each checkout's own preallocated rollout cache: a
randomly initialised model of the default size (4 x 128, single layout, one objective,
the default dataset's 51 features and 23 actions), random inputs, ``--steps`` steps at each
batch size. The two checkouts run in alternation, each in a fresh process, ``--repeats``
times; the best time of each is kept and the ratio printed (> 1: this checkout is faster).
Works with checkouts whose ``generation_step`` returns logits or (logits, cache).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from itertools import product
from pathlib import Path

from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout

from dt.utils.cli import bar_options  # noqa: E402  (the standard library only: loads at once)

SNIPPET = r"""
import json, sys, time, torch
torch.set_num_threads(int(sys.argv[1]))
from dt.model import DecisionTransformerConfig, DecisionTransformerModel
cfg = DecisionTransformerConfig(state_dim=51, num_actions=23, return_dim=1, hidden_size=128,
                                n_layer=4, n_head=4, max_timestep=62, context_steps=64,
                                token_layout="single")
torch.manual_seed(0)
model = DecisionTransformerModel(cfg).eval()
steps = int(sys.argv[2])
out = {}
with torch.no_grad():
    for batch in map(int, sys.argv[3].split(",")):
        g = torch.Generator().manual_seed(0)
        r = torch.randn(batch, steps, 1, generator=g)
        s = torch.randn(batch, steps, 51, generator=g)
        a = torch.randint(0, 23, (batch, steps), generator=g)
        best = float("inf")
        for _ in range(3):
            cache = model.new_cache(batch, steps)
            t0 = time.perf_counter()
            for t in range(steps):
                ts = torch.full((batch,), t, dtype=torch.long)
                model.generation_step(r[:, t], s[:, t], a[:, t - 1] if t else None, ts, cache)
            best = min(best, time.perf_counter() - t0)
        out[batch] = best
print(json.dumps(out))
"""


def run(tree: Path, threads: int, steps: int, batches: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(threads)}
    r = subprocess.run([sys.executable, "-c", SNIPPET, str(threads), str(steps), batches],
                       capture_output=True, text=True, cwd=tree, env=env, check=True)
    return {int(k): v for k, v in json.loads(r.stdout.strip().splitlines()[-1]).items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--other", required=True, help="the other checkout (e.g. a git worktree)")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--batches", default="64,256")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    here = Path(__file__).resolve().parent.parent
    other = Path(args.other).resolve()
    times: dict[str, dict[int, list[float]]] = {"this": {}, "other": {}}
    # one bar over the child processes; it waits while each one times (nothing runs beside it)
    runs = list(product(range(args.repeats), (("this", here), ("other", other))))
    for _, (name, tree) in tqdm(runs, desc="ab_step", unit="run", **bar_options()):
        for b, t in run(tree, args.threads, args.steps, args.batches).items():
            times[name].setdefault(b, []).append(t)
    print(f"cached generation step, 4x128 single layout, {args.steps} steps, {args.threads} "
          f"thread(s), best of {args.repeats} alternating runs (x3 inside each)\n")
    print(f"| batch | this checkout mol/s | {other.name} mol/s | ratio (this / other) |")
    print("|---|---|---|---|")
    for b in times["this"]:
        t_this, t_other = min(times["this"][b]), min(times["other"][b])
        print(f"| {b} | {b / t_this:.0f} | {b / t_other:.0f} | {t_other / t_this:.2f} |")


if __name__ == "__main__":
    main()
