#!/usr/bin/env python
"""Generation quality: does conditioning on a return deliver it, and better than baselines?

    python bench/quality.py                   # full: 10,000 molecules, <= 3000 steps, 7 x 64
    python bench/quality.py --quick           # 1,500 molecules, 200 steps (batch 32), 5 x 32
    python bench/quality.py --tasks qed,logp  # a subset of the tasks
    python bench/quality.py --device cuda --models_dir runs/quality   # train on a GPU ...
    python bench/quality.py --models_dir runs/quality --reuse         # ... evaluate on CPU

Tasks: the single objectives qed, logp, sa and tpsa, and logp,tpsa,sa conditioned together
(one target vector). For each task a dataset is built from the corpus (or reused when a
directory with the same build config exists), then two models are trained on it with the
same budget: the Decision Transformer (DT) and behaviour cloning on the top 10% (BC: the
same network without returns-to-go). Each is calibrated after training (the default
sampling temperature chosen by a sweep on validation returns, as train.py does).

This script chooses the tasks and budgets, builds the datasets and trains the models; the
evaluation is dt.generate.evaluation's (its docstring defines the target sweeps, the rows of the
tables: DT, DT constant R̂, BC top 10%, uniform random, no conditioning, data at the
targets, best of dataset, and the extrapolation probe beyond the dataset's best) and the
tables are dt.generate.report's; its targets table checks the drift targets too (SA and PAINS+Brenk
against the training molecules', per task). Each
target gets --per_target unfiltered rollouts. BC trains on the top 10% as
ModelArguments.top_fraction selects them (train.py --top_fraction 0.1): by the mean of
returns / p95, with SA negated (lower is better).

Before starting it prints an estimate from rough two-core costs (COST) and revises it after
each task from what that task measured (also in the JSON). The full run is designed for under
two hours on two CPU cores (training dominates); on a GPU machine train with --device cuda
--models_dir D, then evaluate here with --reuse.

The reference points are MolGPT's published numbers on GuacaMol (another dataset, another
model size): context, not a like-for-like comparison.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.append(str(Path(__file__).resolve().parent))  # quality_cache, also when imported

from dt.generate.config import CALIBRATION_MOLECULES  # noqa: E402
from dt.utils.cli import machine_info  # noqa: E402
from dt.generate.evaluation import SCREENED  # noqa: E402
from dt.generate.report import (MOLGPT, PROJECT_TARGETS, fmt, summary_table, targets_markdown,  # noqa: E402
                       targets_table, task_report, write_json)
from dt.generate.config import DEFAULT_RERANK, DEFAULT_SCREEN_DRAWS, DEFAULT_SCREEN_TOLERANCE  # noqa: E402
from quality_cache import (ROOT, build_cfg_for, config_hash, determining,  # noqa: E402
                           ensure_dataset, ensure_model, slug)

TASKS = ("qed", "logp", "sa", "tpsa", "logp,tpsa,sa")

# Budgets per mode; every entry is also a flag (an explicit flag wins).
PROFILES = {
    "full": {"molecules": 10_000, "steps": 3000, "eval_steps": 250, "patience": 3, "targets": 7,
             "per_target": 64, "extrapolate": 64, "calibrate": CALIBRATION_MOLECULES,
             "batch_size": 64,
             "hidden_size": 128, "n_layer": 4, "n_head": 4, "fcd_reference": 2000},
    "quick": {"molecules": 1500, "steps": 200, "eval_steps": 50, "patience": 0, "targets": 5,
              "per_target": 32, "extrapolate": 32, "calibrate": 16, "batch_size": 32,
              "hidden_size": 128, "n_layer": 4, "n_head": 4, "fcd_reference": 500},
    "smoke": {"molecules": 150, "steps": 10, "eval_steps": 5, "patience": 1, "targets": 3,
              "per_target": 4, "extrapolate": 4, "calibrate": 4, "batch_size": 16,
              "hidden_size": 32, "n_layer": 2, "n_head": 2, "fcd_reference": 0},
}
# Rough costs on two CPU cores, for the estimate printed before a run (see --help).
COST = {
    "build_s_per_molecule": {"qed": 0.030, "logp": 0.015, "sa": 0.030, "tpsa": 0.015},
    "train_s_per_step": 0.20,  # hidden 128, 4 layers, batch 64, context 64, single layout
    "rollout_s": 0.030,  # one rollout (~30 steps, scored after each edit), batch 256
    "metrics_s_per_molecule": 0.004,
}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Budgets (full / --quick / --smoke): " + "; ".join(
                                    f"{k}: {v['molecules']} molecules, {v['steps']} steps, "
                                    f"{v['targets']}x{v['per_target']} rollouts"
                                    for k, v in PROFILES.items()))
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="smaller budgets (see below)")
    mode.add_argument("--smoke", action="store_true", help="tiny budgets, for tests only")
    p.add_argument("--tasks", default=",".join(TASKS).replace("logp,tpsa,sa", "multi"),
                   help="comma-separated subset of qed,logp,sa,tpsa,multi (multi = the three "
                        "objectives logp,tpsa,sa conditioned together)")
    p.add_argument("--corpus", default=None, help="SMILES corpus (.smi/.csv[.gz]); default: the "
                   "embedded 20,000 MOSES molecules (e.g. /work/shared/data/moses_train.csv.gz)")
    p.add_argument("--molecules", type=int, default=None, help="molecules read from the corpus")
    p.add_argument("--steps", type=int, default=None, help="training steps per model")
    p.add_argument("--eval_steps", type=int, default=None, help="validate every N steps")
    p.add_argument("--patience", type=int, default=None, help="early stopping of the BC "
                   "model: stop after N validations without a lower validation loss and keep "
                   "the best weights (0: train all --steps and keep the last). The DT always "
                   "trains all --steps")
    p.add_argument("--batch_size", type=int, default=None, help="training batch")
    p.add_argument("--hidden_size", type=int, default=None)
    p.add_argument("--n_layer", type=int, default=None)
    p.add_argument("--n_head", type=int, default=None)
    p.add_argument("--targets", type=int, default=None, help="targets in the sweep")
    p.add_argument("--per_target", type=int, default=None, help="rollouts per target")
    p.add_argument("--extrapolate", type=int, default=None,
                   help="rollouts at the beyond-the-best target (0: skip)")
    p.add_argument("--calibrate", type=int, default=None,
                   help="calibration targets of the sampling defaults (temperature, "
                   "guidance), as train.py --calibrate_rollouts (0: skip)")
    p.add_argument("--fcd_reference", type=int, default=None, help="MOSES test molecules "
                   "(seeded sample of --test_corpus) for FCD; 0 skips FCD")
    p.add_argument("--test_corpus", default=str(ROOT.parent / "shared/data/moses_test.csv.gz"),
                   help="held-out molecules for FCD")
    p.add_argument("--rerank", type=int, default=DEFAULT_RERANK,
                   help="k > 1 adds the row 'DT + surrogate screen' (generate.py's default: "
                   "each compound the best of k rollouts by the model's surrogate) with its "
                   "own summary and targets tables; 1: the DT alone")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="dataset-build worker processes")
    p.add_argument("--device", default="cpu", help="training device: cpu or cuda (rollouts and "
                   "metrics run on the CPU either way)")
    p.add_argument("--work_dir", default=None, help="datasets (and models, unless "
                   "--models_dir) go here; default bench/out/quality-work")
    p.add_argument("--models_dir", default=None, help="checkpoints go here (default "
                   "WORK_DIR/models)")
    p.add_argument("--reuse", action="store_true", help="skip training where a checkpoint "
                   "with the same config exists in --models_dir")
    p.add_argument("--json", default=None, help="output JSON (default bench/out/quality.json, "
                   "quality-quick.json, quality-smoke.json)")
    p.add_argument("--no_progress", action="store_true", help="hide progress bars")
    args = p.parse_args(argv)
    args.mode = "smoke" if args.smoke else "quick" if args.quick else "full"
    for k, v in PROFILES[args.mode].items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    names = [t.strip() for t in args.tasks.split(",") if t.strip()]
    names = ["logp,tpsa,sa" if t in ("multi", "logp+tpsa+sa") else t for t in names]
    # "--tasks logp,tpsa,sa" means the three single tasks; "multi" the joint one
    unknown = [t for t in names if t not in TASKS]
    if unknown or not names:
        p.error(f"unknown task(s) {unknown}; choose from qed,logp,sa,tpsa,multi")
    args.task_list = list(dict.fromkeys(names))
    args.work_dir = Path(args.work_dir or ROOT / "bench" / "out" / "quality-work")
    args.models_dir = Path(args.models_dir) if args.models_dir else args.work_dir / "models"
    suffix = {"full": "", "quick": "-quick", "smoke": "-smoke"}[args.mode]
    args.json = Path(args.json or ROOT / "bench" / "out" / f"quality{suffix}.json")
    args.corpus = str(Path(args.corpus).resolve()) if args.corpus else None
    if args.device not in ("cpu", "cuda"):
        p.error("--device must be cpu or cuda")
    if args.rerank < 1:
        p.error(f"--rerank must be at least 1 (1: the DT alone), got {args.rerank}")
    if args.fcd_reference > 0 and not Path(args.test_corpus).is_file():
        p.error(f"--test_corpus {args.test_corpus} not found (or pass --fcd_reference 0)")
    return args


def rollouts_per_task(args, task: str) -> int:
    """Rollouts a task costs: 3 policies over the sweep, extrapolation x2, the DT's
    calibration x9 (3 temperatures x 3 guidance weights), the screen's k per target (its
    first draw: a far target draws again, up to DEFAULT_SCREEN_DRAWS times)."""
    n = 3 * args.targets * args.per_target  # DT, DT constant, uniform (BC below)
    n += args.targets * args.per_target  # BC
    if args.rerank > 1:
        n += args.rerank * args.targets * args.per_target
    if "," not in task:
        n += 2 * args.extrapolate
    return n + 9 * args.calibrate


def estimate_task_s(args, task: str, dataset_built: bool) -> float:
    """Rough seconds for one task on two CPU cores (COST); a GPU trains much faster."""
    total = 0.0
    if not dataset_built:
        total += sum(COST["build_s_per_molecule"][n] for n in task.split(",")) * args.molecules
    scale = (args.hidden_size / 128) * (args.n_layer / 4) * (args.batch_size / 64)
    total += 2 * args.steps * COST["train_s_per_step"] * max(scale, 0.05)
    total += rollouts_per_task(args, task) * COST["rollout_s"]
    return total + 6 * args.targets * args.per_target * COST["metrics_s_per_molecule"]


def measured_rates(res: dict) -> dict:
    """What one task actually cost: build s per molecule, training s per step, rollout s each."""
    from dt.generate.evaluation import GENERATIVE
    ds = res["dataset"]
    train = [m["train"] for m in res["models"].values() if not m["reused"]]
    roll = [m["rollout_s"] for k, m in res["methods"].items() if k in GENERATIVE]
    return {
        "build_s_per_molecule": (ds["build_s"] / max(ds["train_molecules"]
                                                    + ds["validation_molecules"], 1)
                                 if not ds["reused"] else math.nan),
        "train_s_per_step": (sum(t["train_runtime_s"] for t in train)
                             / max(sum(t["steps"] for t in train), 1) if train else math.nan),
        "rollout_s": sum(roll) / max(len(roll) * res["targets"]["n"], 1),
    }


# ----------------------------------------------------------------------------- one task


def run_task(args, task: str, log) -> dict:
    """Build (or reuse) the task's dataset, train (or reuse) DT and BC, evaluate both."""
    from dt.data.dataset import load_trajectories
    from dt.generate.evaluation import dataset_info, evaluate_policies
    from dt.mdp.objectives import ObjectiveSet
    from dt.generate.policy import Policy

    t_task = time.perf_counter()
    names = task.split(",")
    ds_dir, ds_info = ensure_dataset(args, task, log)
    data = load_trajectories(str(ds_dir))
    assert data.meta.objectives and ObjectiveSet.from_json(data.meta.objectives).names == names
    ds_info.update(dataset_info(data))
    models = {kind: ensure_model(args, task, data, ds_info, kind, log) for kind in ("dt", "bc")}
    fcd_ref = None
    if args.fcd_reference > 0:
        from dt.data.corpus import sample_smiles  # the same seeded sample as the prior's card
        fcd_ref = sample_smiles(args.test_corpus, args.fcd_reference, args.seed)
    res = evaluate_policies(
        data, Policy.load(models["dt"]["dir"]), Policy.load(models["bc"]["dir"]),
        n_targets=args.targets, per_target=args.per_target, extrapolate=args.extrapolate,
        seed=args.seed, fcd_reference=fcd_ref, rerank=args.rerank,
        progress=not args.no_progress, log=log)
    return {"task": task, "objectives": names, "dataset": ds_info,
            "models": {k: {kk: v.get(kk) for kk in ("dir", "reused", "train", "eval_trajectory",
                                                    "calibration")} for k, v in models.items()},
            **{k: v for k, v in res.items() if k != "objectives"},
            "seconds": time.perf_counter() - t_task}


def main(argv=None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch
    import transformers
    transformers.logging.set_verbosity_error()
    warnings.filterwarnings("ignore", message=".*use_cpu.*")

    def log(msg: str = "") -> None:
        print(msg, flush=True)

    exists = {}
    for task in args.task_list:
        key = determining(asdict(build_cfg_for(args, task, Path("."))))
        exists[task] = (args.work_dir / "datasets" / f"{slug(task)}-{config_hash(key)}"
                        / "build.json").is_file()
    est = {t: estimate_task_s(args, t, exists[t]) for t in args.task_list}
    log(f"# molDT generation quality ({args.mode})\n")
    log(f"tasks {', '.join(args.task_list)}; {args.molecules} molecules; {args.steps} steps per "
        f"model (batch {args.batch_size}, hidden {args.hidden_size}, {args.n_layer} layers); "
        f"{args.targets} targets x {args.per_target} rollouts; seed {args.seed}; "
        f"training on {args.device}")
    log(f"estimated time: ~{sum(est.values()) / 60:.1f} min on two CPU cores (rough; datasets "
        f"already built: {sum(exists.values())}/{len(exists)}; training "
        f"{'may be skipped (--reuse)' if args.reuse else 'not reused'}; revised after each task)")
    t0 = time.perf_counter()
    torch.manual_seed(args.seed)
    tasks = {}
    for i, task in enumerate(args.task_list):
        log(f"\n[{task}]")
        tasks[task] = res = run_task(args, task, log)
        res["measured"] = measured_rates(res)
        factor = res["seconds"] / max(est[task], 1e-9)
        left = sum(est[t] for t in args.task_list[i + 1:]) * factor
        r = res["measured"]
        log(f"  took {res['seconds']:.0f} s (estimated {est[task]:.0f} s): build "
            f"{fmt(r['build_s_per_molecule'] * 1e3)} ms/molecule, training "
            f"{fmt(r['train_s_per_step'])} s/step, rollouts {fmt(r['rollout_s'] * 1e3)} ms each"
            + (f"; ~{left / 60:.1f} min left" if i + 1 < len(args.task_list) else ""))
    for res in tasks.values():
        log(task_report(res))
    log("\n## Summary (the DT row of each task; realism in parentheses: the training "
        "molecules', then the data at the targets')\n")
    log(summary_table(tasks))
    rows = targets_table(tasks)
    log("\n## Targets (DT rows; MolGPT on GuacaMol as published, not the same data)\n")
    log(targets_markdown(rows))
    screened = None
    if args.rerank > 1:
        log(f"\n## Summary with the surrogate screen (each compound the best of {args.rerank} "
            f"DT rollouts by the surrogate's prediction, up to {args.rerank * DEFAULT_SCREEN_DRAWS} "
            f"where the kept one is predicted farther than {DEFAULT_SCREEN_TOLERANCE:g} sd from "
            "its target; generate.py's default)\n")
        log(summary_table(tasks, SCREENED))
        screened = targets_table(tasks, SCREENED)
        log("\n## Targets with the surrogate screen\n")
        log(targets_markdown(screened))
    elapsed = time.perf_counter() - t0
    log(f"\n{sum(r['met'] for r in rows)}/{len(rows)} targets met by the DT"
        + (f", {sum(r['met'] for r in screened)}/{len(screened)} with the screen"
           if screened else "")
        + f"; {elapsed / 60:.1f} min (estimate was {sum(est.values()) / 60:.1f} min)")
    out = {
        "mode": args.mode, "command": " ".join([Path(sys.argv[0]).name, *(argv or sys.argv[1:])]),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "machine": machine_info(),
        "tasks": tasks, "reference": {"molgpt_guacamol": MOLGPT,
                                      "project_targets": PROJECT_TARGETS},
        "targets_table": rows, "targets_met": sum(r["met"] for r in rows),
        "targets_total": len(rows), "targets_table_screened": screened,
        "targets_met_screened": sum(r["met"] for r in screened) if screened else None,
        "estimate_s": est, "cost_model": COST,
        "elapsed_s": elapsed,
    }
    write_json(args.json, out)
    log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
