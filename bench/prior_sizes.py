#!/usr/bin/env python
"""Prior model sizes at equal wall time: validation loss against minutes of training.

    python bench/prior_sizes.py runs/prior-4x128 runs/prior-6x192 --png bench/out/prior_sizes.png

Reads each run's ``training_log.jsonl`` (Trainer's log, written at the end of training) and
places every evaluation at its wall time, steps x the run's mean seconds per step (the runs
of priors/train_moses.sh ran side by side, one thread each, so their throughput was steady).
Prints a table of the validation loss each size had reached at the same minutes, and draws
the curves.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def curve(run: Path) -> dict:
    """A finished run (its training_log.jsonl), or one stopped early: then the newest
    checkpoint's trainer_state.json gives the evaluations, and the checkpoints' times on
    disk the seconds per step (a line through them)."""
    if (run / "training_log.jsonl").is_file():
        log = [json.loads(line) for line in open(run / "training_log.jsonl")]
        final = next(r for r in reversed(log) if "train_runtime" in r)
        steps = max(r.get("step", 0) for r in log)
        per_step = final["train_runtime"] / steps
        cfg = json.loads((run / "config.json").read_text())
        note = ""
    else:
        ckpts = sorted(run.glob("checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))
        if len(ckpts) < 2:
            raise SystemExit(f"{run}: no training_log.jsonl and fewer than two checkpoints")
        log = json.loads((ckpts[-1] / "trainer_state.json").read_text())["log_history"]
        xs = [int(p.name.split("-")[1]) for p in ckpts]
        ts = [(p / "trainer_state.json").stat().st_mtime for p in ckpts]
        per_step = (ts[-1] - ts[0]) / (xs[-1] - xs[0])
        steps = xs[-1]
        cfg = json.loads((ckpts[-1] / "config.json").read_text())
        note = " (stopped early; timing from its checkpoints)"
    evals = [(r["step"] * per_step / 60, r["eval_loss"]) for r in log if "eval_loss" in r]
    return {"name": f"{cfg['n_layer']} x {cfg['hidden_size']}", "steps": steps,
            "minutes": steps * per_step / 60, "s_per_step": per_step, "evals": evals,
            "note": note}


def at(c: dict, minute: float) -> float | None:
    """The last validation loss reached by ``minute`` (None before the first evaluation)."""
    done = [loss for m, loss in c["evals"] if m <= minute + 1e-9]
    return done[-1] if done else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--png", default=None)
    args = ap.parse_args(argv)
    curves = [curve(Path(r)) for r in args.runs]
    horizon = min(c["minutes"] for c in curves)
    marks = [m for m in (10, 20, 30, 40, 50, 60, 70, 80) if m < horizon] + [horizon]
    print("| minutes | " + " | ".join(f"{c['name']} val loss" for c in curves) + " |")
    print("|---|" + "---|" * len(curves))
    for m in marks:
        cells = [at(c, m) for c in curves]
        print(f"| {m:.0f} | " + " | ".join("" if v is None else f"{v:.4f}" for v in cells) + " |")
    for c in curves:
        print(f"{c['name']}: {c['steps']} steps in {c['minutes']:.1f} min "
              f"({c['s_per_step']:.2f} s/step), last validation loss {c['evals'][-1][1]:.4f}"
              f"{c['note']}")
    if args.png:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
        for c in curves:
            x, y = np.array(c["evals"]).T
            ax.plot(x, y, "o-", label=f"{c['name']} ({c['steps']} steps)")
        ax.set_xlabel("minutes of training (one CPU thread each, side by side)")
        ax.set_ylabel("validation action cross-entropy")
        ax.set_title("molDT prior: model size at equal wall time")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        Path(args.png).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.png)
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
