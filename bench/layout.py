#!/usr/bin/env python
"""Token layout: calibration per minute of training, "triple" (R̂_t, s_t, a_t) vs "single".

    python bench/layout.py --dataset data/default-traj --minutes 5

Each layout is trained for the same wall-clock budget on the same dataset (a pilot of 10
steps estimates its step time so the cosine schedule spans the budget; a callback stops at
the budget), then calibrated as train.py does, then swept over targets from the 5th to the
95th percentile of the training returns (first objective), unfiltered. Prints steps done,
final validation loss, MAD and Spearman per layout, and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import transformers  # noqa: E402
from transformers import TrainerCallback  # noqa: E402

from dt.chem.metrics import calibration  # noqa: E402
from dt.mdp.scorer import Scorer  # noqa: E402
from dt.generate.calibration import CALIBRATION_MOLECULES, calibrate_on_data  # noqa: E402
from dt.generate.policy import Policy  # noqa: E402
from dt.generate.rollout import SamplingConfig, rollout  # noqa: E402
from dt.data.dataset import load_trajectories  # noqa: E402
from dt.train.trainer import DTTrainingArguments, ModelArguments, TimeBudgetCallback, train  # noqa: E402


class _StepClock(TrainerCallback):
    """Wall time of steps 5..25 of a pilot run: the steady-state seconds per step."""

    def __init__(self):
        self.marks: dict[int, float] = {}

    def on_step_end(self, args, state, control, **kwargs):
        if state.global_step in (5, 25):
            self.marks[state.global_step] = time.perf_counter()


def run(layout: str, data, out: Path, seconds: float, batch: int, seed: int) -> dict:
    margs = ModelArguments(token_layout=layout)
    pilot = DTTrainingArguments(output_dir=str(out / "pilot"), max_steps=25, eval_strategy="no",
                                save_strategy="no", disable_tqdm=True, report_to="none",
                                per_device_train_batch_size=batch, seed=seed)
    clock = _StepClock()
    train(data, margs, pilot, callbacks=[clock])
    step_s = (clock.marks[25] - clock.marks[5]) / 20
    steps = max(20, int(seconds / step_s))
    args = DTTrainingArguments(output_dir=str(out / layout), max_steps=steps,
                               eval_steps=max(steps // 6, 10), save_strategy="no",
                               disable_tqdm=False, report_to="none", logging_steps=25,
                               per_device_train_batch_size=batch, seed=seed)
    res = train(data, margs, args, callbacks=[TimeBudgetCallback(seconds)])
    calibrate_on_data(res.output_dir, data, CALIBRATION_MOLECULES, seed=seed, likelihoods=False)
    return {"layout": layout, "pilot_step_s": step_s, "planned_steps": steps, "steps": res.steps,
            "train_s": res.train_runtime_s, "eval_loss": res.eval.get("eval_loss"),
            "eval_accuracy": res.eval.get("eval_accuracy"), "dir": res.output_dir}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="data/default-traj")
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--out", default="bench/out/layout")
    ap.add_argument("--targets", type=int, default=5)
    ap.add_argument("--per_target", type=int, default=64)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="bench/out/layout.json")
    ap.add_argument("--layouts", default="triple,single")
    args = ap.parse_args()
    transformers.logging.set_verbosity_error()
    data = load_trajectories(args.dataset)
    first = data.train.returns[:, 0]
    targets = np.linspace(np.quantile(first, 0.05), np.quantile(first, 0.95), args.targets)
    rows = []
    for layout in args.layouts.split(","):
        r = run(layout, data, Path(args.out), args.minutes * 60, args.batch, args.seed)
        policy = Policy.load(r["dir"])
        base = np.array([policy.return_range()[n]["p50"] for n in policy.names])
        tv = np.repeat(targets, args.per_target)
        tgt = np.tile(base, (len(tv), 1))
        tgt[:, 0] = tv
        res = rollout(policy, tgt, SamplingConfig(seed=args.seed), Scorer(policy.objectives),
                      progress=True)
        cal = calibration(tv, np.array([x.achieved[0] for x in res]), tolerance=0.05)
        r.update(temperature=policy.default_temperature, mad=cal["mad"],
                 spearman=cal["spearman"], within_0_05=cal["within_tol"],
                 stopped=float(np.mean([x.stopped for x in res])))
        rows.append(r)
    print(f"\n{args.minutes:g} min of training each on {args.dataset}, objective "
          f"{policy.names[0]}, targets {np.round(targets, 3).tolist()} x {args.per_target}\n")
    print("| layout | steps | train s | val loss | val acc | T | MAD | Spearman | within 0.05 "
          "| stopped |\n|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['layout']} | {r['steps']} | {r['train_s']:.0f} | {r['eval_loss']:.4f} | "
              f"{r['eval_accuracy']:.3f} | {r['temperature']} | {r['mad']:.4f} | "
              f"{r['spearman']:.3f} | {r['within_0_05']:.3f} | {r['stopped']:.2f} |")
    Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
