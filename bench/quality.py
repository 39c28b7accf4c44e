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

Targets sweep the training return range: for one objective, evenly spaced values from the
5th to the 95th percentile of the training returns; for several objectives, target vectors
drawn (seeded) from held-out validation molecules' returns, so that every combination is
one a real molecule has. Each target gets --per_target unfiltered rollouts.

Rows of the tables (all on the same data):
  DT                 closed loop: R̂ is decremented by the reward observed after each edit.
  DT constant R̂      the same trained DT with R̂ held at the target (closed_loop=False).
  BC top 10%         ignores the target; its MAD/Spearman are of its outputs against the same
                     target sweep (what a target-blind generator scores). "Top" is by the
                     mean of returns / p95, with SA negated (lower is better); selected here
                     rather than by ModelArguments.top_fraction, which would keep the
                     highest-SA 10% for sa.
  uniform random     uniform over the grammar's legal actions, same step limit.
  no conditioning    for each target, a training molecule drawn at random (seeded): the MAD
                     floor any conditioning must beat.
  best of dataset    the top training molecules: top-1/10/100 over the whole training set;
                     its set metrics are of the top N by the (first) objective, N = the
                     rollouts per method; no calibration.

Also an extrapolation probe (single objectives): a target beyond the dataset's best (max +
10% of the range; for sa, min - 10%), top-1/10 of what comes back against the dataset's.

Before starting it prints an estimate from rough two-core costs (COST) and revises it after
each task from what that task measured (also in the JSON). The full run is designed for under
two hours on two CPU cores (training dominates); on a GPU machine train with --device cuda
--models_dir D, then evaluate here with --reuse.

The reference points are MolGPT's published numbers on GuacaMol (another dataset, another
model size): context, not a like-for-like comparison.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import shutil
import sys
import time
import warnings
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from dt.files import write_text_atomic
from dt.objectives import LOWER_IS_BETTER

ROOT = Path(__file__).resolve().parent.parent
TASKS = ("qed", "logp", "sa", "tpsa", "logp,tpsa,sa")
TOLERANCE = {"qed": 0.05, "logp": 0.25, "sa": 0.25, "tpsa": 5.0}
TOP_KS = (1, 10, 100)
EXTRAPOLATE_FRACTION = 0.10  # target = best + 10% of the training range
BC_FRACTION = 0.10  # behaviour cloning on the best 10% of training trajectories
STILL_FALLING = 0.01  # last eval loss more than 1% below the previous one
DRIFT_REFERENCE = 2000  # training molecules sampled for the drift reference
# MolGPT (Bagal et al. 2021), GuacaMol, as published.
MOLGPT = {
    "validity": 0.97, "uniqueness": 0.997, "novelty": 0.97,
    "mad": {"qed": 0.056, "logp": 0.230, "sa": 0.133, "tpsa": 3.56},
    "mad_multi": {"tpsa": 3.80, "logp": 0.268, "sa": 0.180},
}
PROJECT_TARGETS = {"validity": 1.0, "uniqueness": 0.99, "novelty": 0.9,
                   "mad": "below MolGPT's", "spearman": 0.9}

# Budgets per mode; every entry is also a flag (an explicit flag wins).
PROFILES = {
    "full": {"molecules": 10_000, "steps": 3000, "eval_steps": 250, "patience": 3, "targets": 7,
             "per_target": 64, "extrapolate": 64, "calibrate": 64, "batch_size": 64,
             "hidden_size": 128, "n_layer": 4, "n_head": 4, "fcd_reference": 2000},
    "quick": {"molecules": 1500, "steps": 200, "eval_steps": 50, "patience": 0, "targets": 5,
              "per_target": 32, "extrapolate": 32, "calibrate": 16, "batch_size": 32,
              "hidden_size": 128, "n_layer": 4, "n_head": 4, "fcd_reference": 500},
    "smoke": {"molecules": 150, "steps": 10, "eval_steps": 5, "patience": 1, "targets": 3,
              "per_target": 4,
              "extrapolate": 4, "calibrate": 4, "batch_size": 16, "hidden_size": 32,
              "n_layer": 2, "n_head": 2, "fcd_reference": 0},
}
# Rough costs on two CPU cores, for the estimate printed before a run (see --help).
COST = {
    "build_s_per_molecule": {"qed": 0.030, "logp": 0.015, "sa": 0.030, "tpsa": 0.015},
    "train_s_per_step": 0.20,  # hidden 128, 4 layers, batch 64, context 64, single layout
    "rollout_s": 0.030,  # one rollout (~30 steps, scored after each edit), batch 256
    "metrics_s_per_molecule": 0.004,
}

METHODS = ("DT", "DT constant R̂", "BC top 10%", "uniform random", "no conditioning",
           "best of dataset")
GENERATIVE = ("DT", "DT constant R̂", "BC top 10%", "uniform random")


# ----------------------------------------------------------------------------- pure helpers


def slug(task: str) -> str:
    return task.replace(",", "+")


def config_hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


def target_sweep(returns: np.ndarray, n: int, lo: float = 5.0, hi: float = 95.0) -> np.ndarray:
    """[n, K] targets evenly spaced from the lo-th to the hi-th percentile of ``returns``
    [N, K], each objective on its own (use for one objective; several would pair the p05 of
    one with the p05 of another, which no molecule may have)."""
    returns = np.asarray(returns, dtype=np.float64).reshape(len(returns), -1)
    if n < 1:
        raise ValueError(f"need at least one target, got {n}")
    ok = returns[~np.isnan(returns).any(1)]
    low, high = np.percentile(ok, lo, axis=0), np.percentile(ok, hi, axis=0)
    if n == 1:
        return ((low + high) / 2)[None, :]
    return np.linspace(low, high, n)


def sampled_targets(returns: np.ndarray, n: int, seed: int) -> np.ndarray:
    """[n, K] target vectors: returns of n held-out molecules drawn without replacement
    (with replacement if fewer), sorted by their first objective for readability."""
    returns = np.asarray(returns, dtype=np.float64).reshape(len(returns), -1)
    ok = returns[~np.isnan(returns).any(1)]
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(ok), n, replace=len(ok) < n)
    picked = ok[rows]
    return picked[np.argsort(picked[:, 0], kind="stable")]


def extrapolation_target(returns: np.ndarray, lower_is_better: bool,
                         fraction: float = EXTRAPOLATE_FRACTION) -> float:
    """A target beyond the dataset's best: max + fraction of the range (min - for SA)."""
    x = np.asarray(returns, dtype=np.float64)
    x = x[~np.isnan(x)]
    lo, hi = float(x.min()), float(x.max())
    span = hi - lo
    return lo - fraction * span if lower_is_better else hi + fraction * span


def eval_trajectory(log_path: Path) -> dict:
    """First/last validation losses of a run's training_log.jsonl and whether it was
    still falling (last more than 1% below the previous one)."""
    evals = []
    if log_path.is_file():
        for line in log_path.read_text().splitlines():
            row = json.loads(line) if line.strip() else {}
            if "eval_loss" in row:
                evals.append((int(row.get("step", 0)), float(row["eval_loss"])))
    # trainer.evaluate() after training logs a second row at the last step: keep the last
    by_step: dict[int, float] = {}
    for step, loss in evals:
        by_step[step] = loss
    steps = sorted(by_step)
    losses = [by_step[s] for s in steps]
    falling = len(losses) >= 2 and losses[-1] < losses[-2] * (1 - STILL_FALLING)
    return {"eval_steps": steps, "eval_losses": losses,
            "first_eval_loss": losses[0] if losses else math.nan,
            "last_eval_loss": losses[-1] if losses else math.nan,
            "still_falling": bool(falling)}


def clean(obj):
    """JSON-safe copy: NaN/inf -> None, numpy scalars -> Python."""
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_json_atomic(path: Path, obj) -> None:
    write_text_atomic(path, json.dumps(clean(obj), indent=1, allow_nan=False) + "\n")


def fmt(v, digits: int = 3) -> str:
    if v is None or isinstance(v, str):
        return "—" if v is None else v
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    if not math.isfinite(v):
        return "—"
    if abs(v) >= 100:
        return f"{v:.1f}"
    if abs(v) >= 10:
        return f"{v:.2f}"
    return f"{v:.{digits}f}"


def markdown(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- set-up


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
    p.add_argument("--patience", type=int, default=None, help="early stopping: stop after N "
                   "validations without a lower validation loss and keep the best weights "
                   "(0: train all --steps and keep the last)")
    p.add_argument("--batch_size", type=int, default=None, help="training batch")
    p.add_argument("--hidden_size", type=int, default=None)
    p.add_argument("--n_layer", type=int, default=None)
    p.add_argument("--n_head", type=int, default=None)
    p.add_argument("--targets", type=int, default=None, help="targets in the sweep")
    p.add_argument("--per_target", type=int, default=None, help="rollouts per target")
    p.add_argument("--extrapolate", type=int, default=None,
                   help="rollouts at the beyond-the-best target (0: skip)")
    p.add_argument("--calibrate", type=int, default=None,
                   help="validation returns for the temperature calibration (0: skip)")
    p.add_argument("--fcd_reference", type=int, default=None, help="MOSES test molecules "
                   "(seeded sample of --test_corpus) for FCD; 0 skips FCD")
    p.add_argument("--test_corpus", default=str(ROOT.parent / "shared/data/moses_test.csv.gz"),
                   help="held-out molecules for FCD")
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
    if args.fcd_reference > 0 and not Path(args.test_corpus).is_file():
        p.error(f"--test_corpus {args.test_corpus} not found (or pass --fcd_reference 0)")
    return args


def rollouts_per_task(args, task: str) -> int:
    """Rollouts a task costs: 3 policies over the sweep, extrapolation x2, calibration x2x3."""
    n = 3 * args.targets * args.per_target  # DT, DT constant, uniform (BC below)
    n += args.targets * args.per_target  # BC
    if "," not in task:
        n += 2 * args.extrapolate
    return n + 2 * 3 * args.calibrate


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


# ----------------------------------------------------------------------------- stages


def build_cfg_for(args, task: str, out: Path):
    from dt.trajectories import DEFAULT_CORPUS, BuildConfig
    return BuildConfig(input=args.corpus or str(DEFAULT_CORPUS), objective=task, out=str(out),
                       max_molecules=args.molecules, workers=args.workers, seed=args.seed,
                       val_fraction=0.05, progress=not args.no_progress, overwrite=True)


def _determining(config: dict) -> dict:
    """The build-config entries the data depends on (not where it went or how many workers)."""
    out = {k: v for k, v in config.items() if k not in ("out", "workers", "progress",
                                                        "overwrite", "chunk_size", "shard_rows")}
    path = Path(out.get("input", ""))
    if path.is_absolute() and path.is_relative_to(ROOT):  # the same key on another checkout
        out["input"] = str(path.relative_to(ROOT))
    return out


def ensure_dataset(args, task: str, log) -> tuple[Path, dict]:
    from dt.trajectories import build_dataset
    probe = build_cfg_for(args, task, Path("."))
    key = _determining(asdict(probe))
    out = args.work_dir / "datasets" / f"{slug(task)}-{config_hash(key)}"
    cfg = build_cfg_for(args, task, out)
    info = {"dir": str(out), "config": key, "reused": False, "build_s": 0.0}
    build_json = out / "build.json"
    if build_json.is_file():
        try:
            if _determining(json.loads(build_json.read_text()).get("config", {})) == key:
                info["reused"] = True
                log(f"  dataset: reusing {out}")
                return out, info
        except (OSError, json.JSONDecodeError):
            pass
    log(f"  dataset: building {out} ({args.molecules} molecules, objective {task}) ...")
    t0 = time.perf_counter()
    build_dataset(cfg)
    info["build_s"] = time.perf_counter() - t0
    return out, info


def training_key(args, dataset_info: dict, kind: str) -> dict:
    return {"dataset": dataset_info["config"], "kind": kind, "steps": args.steps,
            "eval_steps": args.eval_steps, "patience": args.patience,
            "batch_size": args.batch_size,
            "hidden_size": args.hidden_size, "n_layer": args.n_layer, "n_head": args.n_head,
            "seed": args.seed, "calibrate": args.calibrate,
            "selection": f"top {BC_FRACTION:g}, lower-is-better aware" if kind == "bc" else "all"}


def ensure_model(args, task: str, data, dataset_info: dict, kind: str, log) -> dict:
    """Train (or reuse) the DT (kind 'dt') or BC (kind 'bc') model; calibrate it."""
    from dt.objectives import ObjectiveSet
    from dt.calibration import calibrate_checkpoint
    from transformers import EarlyStoppingCallback

    from dt.training import DTTrainingArguments, LoadedData, ModelArguments, train

    key = training_key(args, dataset_info, kind)
    out = args.models_dir / f"{slug(task)}-{kind}-{config_hash(key)}"
    record_path = out / "bench_quality.json"
    if args.reuse and record_path.is_file() and (out / "model.safetensors").is_file():
        try:
            record = json.loads(record_path.read_text())
        except (OSError, json.JSONDecodeError):
            record = {}
        if record.get("key") == clean(key):
            log(f"  {kind}: reusing {out} (trained {record['train']['steps']} steps)")
            return {**record, "dir": str(out), "reused": True}
    if kind == "bc":  # the top 10% by return, low SA counting as better
        signs = ObjectiveSet.from_json(data.meta.objectives).signs()
        data = LoadedData(data.meta, data.train.top_fraction(BC_FRACTION, signs), data.validation)
    model_args = ModelArguments(hidden_size=args.hidden_size, n_layer=args.n_layer,
                                n_head=args.n_head, condition_on_returns=kind == "dt",
                                top_fraction=1.0)
    # Early stopping keeps each model's best validation loss: a fixed step budget would stop
    # the DT before its plateau or let the BC model (10% of the data) overfit for most of it.
    stopping = args.patience > 0
    targs = DTTrainingArguments(
        output_dir=str(out), max_steps=args.steps, eval_steps=args.eval_steps,
        save_strategy="steps" if stopping else "no", save_steps=args.eval_steps,
        save_total_limit=1, load_best_model_at_end=stopping, metric_for_best_model="eval_loss",
        greater_is_better=False, logging_steps=max(1, min(25, args.eval_steps)),
        per_device_train_batch_size=args.batch_size, seed=args.seed,
        disable_tqdm=args.no_progress, report_to="none", use_cpu=args.device == "cpu")
    callbacks = [EarlyStoppingCallback(early_stopping_patience=args.patience)] if stopping else []
    log(f"  {kind}: training up to {args.steps} steps into {out}"
        f"{f' (early stopping, patience {args.patience})' if stopping else ''} ...")
    t0 = time.perf_counter()
    result = train(data, model_args, targs, callbacks=callbacks)
    wall = time.perf_counter() - t0
    for ckpt in out.glob("checkpoint-*"):  # the best weights are already in OUT itself
        shutil.rmtree(ckpt, ignore_errors=True)
    calibration = None
    if args.calibrate > 0:
        source = data.validation if data.validation is not None else data.train
        rng = np.random.default_rng(args.seed)
        pick = rng.choice(len(source), min(args.calibrate, len(source)), replace=False)
        calibration = calibrate_checkpoint(out, source.returns[pick], seed=args.seed)
        calibration["source"] = "validation" if data.validation is not None else "train"
    record = {"key": key, "train": {**asdict(result), "wall_s": wall},
              "eval_trajectory": eval_trajectory(out / "training_log.jsonl"),
              "calibration": calibration}
    write_json_atomic(record_path, record)
    return {**clean(record), "dir": str(out), "reused": False}


def evaluate_set(smiles: list[str], achieved: np.ndarray, targets: np.ndarray | None,
                 names: list[str], stopped: np.ndarray | None, training_hashes,
                 reference: dict, seed: int, fcd_ref=None) -> dict:
    """Every metric of one batch of molecules (invalid entries as ""); FCD against ``fcd_ref``
    (``metrics.fcd_reference`` statistics) when given."""
    from dt import metrics

    m = metrics.summarize(smiles, training=training_hashes)
    out = {k: m[k] for k in ("n", "n_valid", "validity", "uniqueness", "novelty",
                             "internal_diversity", "pass_all")}
    out["unique@1000"] = (metrics.uniqueness(smiles, 1000) if m["n_valid"] >= 1000
                          else math.nan)
    d = metrics.drift(smiles, [], seed=seed)
    for k in ("qed_mean", "qed_sd", "sa_mean", "sa_sd", "heavy_atoms_mean"):
        out[k] = d[k]
    out.update({f"ref_{k}": reference[k] for k in ("qed_mean", "qed_sd", "sa_mean", "sa_sd",
                                                   "heavy_atoms_mean")})
    out["ring8_fraction"] = metrics.large_ring_fraction(smiles)
    out["ref_ring8_fraction"] = reference.get("ring8_fraction", math.nan)
    out["fcd"] = metrics.fcd(smiles, fcd_ref) if fcd_ref is not None else math.nan
    out["stopped"] = float(np.mean(stopped)) if stopped is not None and len(stopped) else math.nan
    per = {}
    for j, name in enumerate(names):
        entry = metrics.top_k(smiles, achieved[:, j], TOP_KS, largest=name not in LOWER_IS_BETTER)
        if targets is not None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                entry.update(metrics.calibration(targets[:, j], achieved[:, j], TOLERANCE[name]))
        else:
            entry.update({"mad": math.nan, "spearman": math.nan, "within_tol": math.nan})
        entry["mean_achieved"] = float(np.nanmean(achieved[:, j])) if len(achieved) and \
            not np.isnan(achieved[:, j]).all() else math.nan
        per[name] = entry
    out["objectives"] = per
    return out


def run_policy(policy, targets, scorer, seed: int, progress: bool, **cfg_kw):
    from dt.sampling import SamplingConfig, rollout
    t0 = time.perf_counter()
    res = rollout(policy, targets, SamplingConfig(seed=seed, **cfg_kw), scorer, progress=progress)
    return {"smiles": [r.smiles for r in res],
            "achieved": np.stack([r.achieved for r in res]).astype(np.float64),
            "stopped": np.array([r.stopped for r in res]),
            "seconds": time.perf_counter() - t0}


def drift_warnings(task: str, method: str, m: dict) -> list[str]:
    names = task.split(",")
    out = []
    if "sa" not in names and m["sa_mean"] - m["ref_sa_mean"] > 0.5:
        out.append(f"mean SA {m['sa_mean']:.2f} vs {m['ref_sa_mean']:.2f} in the training set")
    if "qed" not in names and m["qed_mean"] < m["ref_qed_mean"] - 0.1:
        out.append(f"mean QED {m['qed_mean']:.2f} vs {m['ref_qed_mean']:.2f} in the training set")
    ref_ha = m["ref_heavy_atoms_mean"]
    if ref_ha and math.isfinite(m["heavy_atoms_mean"]) and \
            abs(m["heavy_atoms_mean"] - ref_ha) > 0.3 * ref_ha:
        out.append(f"mean heavy atoms {m['heavy_atoms_mean']:.1f} vs {ref_ha:.1f} in the "
                   "training set")
    if not out:
        return []
    line = (f"warning: {task} / {method}: {'; '.join(out)}; a high score reached by long, "
            "odd molecules is not a success")
    return [line]


def run_task(args, task: str, log) -> dict:
    from dt import metrics
    from dt.objectives import ObjectiveSet
    from dt.sampling import Policy
    from dt.scoring import Scorer, default_workers
    from dt.training import load_training_molecules, load_trajectories

    t_task = time.perf_counter()
    names = task.split(",")
    ds_dir, ds_info = ensure_dataset(args, task, log)
    data = load_trajectories(str(ds_dir))
    assert data.meta.objectives and ObjectiveSet.from_json(data.meta.objectives).names == names
    ds_info.update({"train_molecules": len(data.train),
                    "validation_molecules": len(data.validation) if data.validation else 0,
                    "returns": data.meta.build.get("summary", {}).get("returns", {})})
    models = {kind: ensure_model(args, task, data, ds_info, kind, log) for kind in ("dt", "bc")}
    dt_policy, bc_policy = Policy.load(models["dt"]["dir"]), Policy.load(models["bc"]["dir"])
    scorer = Scorer(dt_policy.objectives, workers=default_workers())  # same rollouts, faster
    try:
        hashes = load_training_molecules(models["dt"]["dir"])
        rng = np.random.default_rng(args.seed)
        train_ret = data.train.returns.astype(np.float64)

        # the target sweep
        if len(names) == 1:
            levels = target_sweep(train_ret, args.targets)
            how = (f"{args.targets} values evenly from p05 to p95 of the training returns "
                   f"({levels[0, 0]:.3g} .. {levels[-1, 0]:.3g})")
        else:
            src = data.validation if data.validation is not None and len(data.validation) else data.train
            levels = sampled_targets(src.returns, args.targets, args.seed)
            how = (f"{args.targets} target vectors drawn (seed {args.seed}) from the returns of "
                   f"{'held-out validation' if src is data.validation else 'training'} molecules, "
                   "so each combination is one a real molecule has")
        targets = np.repeat(levels, args.per_target, axis=0)  # [T * per_target, K]
        progress = not args.no_progress

        # drift reference: <= 2000 training molecules
        ref_rows = rng.choice(len(data.train), min(DRIFT_REFERENCE, len(data.train)), replace=False)
        reference = metrics.drift([], [data.train.smiles[i] for i in ref_rows], seed=args.seed)
        reference = {k.removeprefix("ref_"): v for k, v in reference.items() if k.startswith("ref_")}
        reference["ring8_fraction"] = metrics.large_ring_fraction(
            [data.train.smiles[i] for i in ref_rows])
        fcd_ref = None
        if args.fcd_reference > 0:
            from priors.card import sample_corpus  # the same seeded sample as the prior's card
            fcd_ref = metrics.fcd_reference(sample_corpus(args.test_corpus, args.fcd_reference,
                                                          args.seed))

        runs = {}
        log(f"  rollouts: {len(targets)} per policy ({how})")
        runs["DT"] = run_policy(dt_policy, targets, scorer, args.seed, progress)
        runs["DT constant R̂"] = run_policy(dt_policy, targets, scorer, args.seed, progress,
                                           closed_loop=False)
        runs["BC top 10%"] = run_policy(bc_policy, targets, scorer, args.seed, progress)
        runs["uniform random"] = run_policy(dt_policy, targets, scorer, args.seed, progress,
                                            uniform=True, max_steps=dt_policy.default_max_steps)
        pick = rng.choice(len(data.train), len(targets), replace=len(data.train) < len(targets))
        runs["no conditioning"] = {"smiles": [data.train.smiles[i] for i in pick],
                                   "achieved": train_ret[pick], "stopped": None, "seconds": 0.0}

        results = {}
        for name, r in runs.items():
            results[name] = evaluate_set(r["smiles"], r["achieved"], targets, names, r["stopped"],
                                         hashes, reference, args.seed, fcd_ref)
            results[name]["rollout_s"] = r["seconds"]
        # best of dataset: the top training molecules (set metrics over as many as were sampled)
        best = {}
        for j, name in enumerate(names):
            order = np.argsort(train_ret[:, j] if name in LOWER_IS_BETTER else -train_ret[:, j],
                               kind="stable")[:len(targets)]
            best[name] = order
        first = best[names[0]]
        results["best of dataset"] = evaluate_set(
            [data.train.smiles[i] for i in first], train_ret[first], None, names, None, hashes,
            reference, args.seed, fcd_ref)
        for j, name in enumerate(names):  # each objective's top-k over the whole training set
            results["best of dataset"]["objectives"][name].update(metrics.top_k(
                data.train.smiles, train_ret[:, j], TOP_KS, largest=name not in LOWER_IS_BETTER))
        results["best of dataset"]["rollout_s"] = 0.0

        # beyond the best (single objectives)
        extrapolation = None
        if len(names) == 1 and args.extrapolate > 0:
            name = names[0]
            t = extrapolation_target(train_ret[:, 0], name in LOWER_IS_BETTER)
            ext_targets = np.full((args.extrapolate, 1), t)
            data_top = metrics.top_k(data.train.smiles, train_ret[:, 0], (1, 10),
                                     largest=name not in LOWER_IS_BETTER)
            extrapolation = {"target": t, "rollouts": args.extrapolate, "dataset": data_top,
                             "methods": {}}
            for method, kw in (("DT", {}), ("DT constant R̂", {"closed_loop": False})):
                r = run_policy(dt_policy, ext_targets, scorer, args.seed + 1, progress, **kw)
                top = metrics.top_k(r["smiles"], r["achieved"][:, 0], (1, 10),
                                    largest=name not in LOWER_IS_BETTER)
                ach = r["achieved"][:, 0]
                best_val = float(np.nanmin(train_ret[:, 0]) if name in LOWER_IS_BETTER
                                 else np.nanmax(train_ret[:, 0]))
                beyond = (ach < best_val) if name in LOWER_IS_BETTER else (ach > best_val)
                extrapolation["methods"][method] = {
                    **top, "validity": metrics.validity(r["smiles"]),
                    "mean_achieved": float(np.nanmean(ach)) if not np.isnan(ach).all() else math.nan,
                    "beyond_dataset_best": float(np.mean(beyond)),
                    "novelty": metrics.novelty(r["smiles"], hashes)}

    finally:
        scorer.close()
    warns = []
    for method in GENERATIVE:
        warns += drift_warnings(task, method, results[method])
    return {"task": task, "objectives": names, "dataset": ds_info,
            "models": {k: {kk: v.get(kk) for kk in ("dir", "reused", "train", "eval_trajectory",
                                                    "calibration")} for k, v in models.items()},
            "targets": {"how": how, "levels": levels, "per_target": args.per_target,
                        "n": len(targets)},
            "tolerance": {n: TOLERANCE[n] for n in names},
            "methods": results, "extrapolation": extrapolation, "warnings": warns,
            "seconds": time.perf_counter() - t_task}


# ----------------------------------------------------------------------------- reporting


def training_table(res: dict) -> str:
    rows = []
    for kind, label in (("dt", "DT"), ("bc", "BC top 10%")):
        m = res["models"][kind]
        tr, ev, cal = m["train"], m["eval_trajectory"], m.get("calibration") or {}
        final = (tr.get("eval") or {})
        rows.append([label, tr["steps"], tr.get("best_step") or tr["steps"],
                     tr.get("train_runtime_s"), tr.get("train_loss"), ev["first_eval_loss"],
                     ev["last_eval_loss"], final.get("eval_loss"), final.get("eval_accuracy"),
                     final.get("eval_stop_accuracy"), (cal.get("temperature") or {}).get("best"),
                     "yes" if ev["still_falling"] else "no",
                     "reused" if m["reused"] else "trained"])
    return markdown(["model", "steps run", "weights of step", "train s", "train loss",
                     "first val loss", "last val loss", "kept val loss", "val acc",
                     "val STOP acc", "temperature", "still falling", "checkpoint"], rows)


def set_table(res: dict) -> str:
    rows = []
    for method in METHODS:
        m = res["methods"][method]
        rows.append([method, m["validity"], m["uniqueness"], m["unique@1000"], m["novelty"],
                     m["internal_diversity"], m["pass_all"], m["stopped"],
                     m["heavy_atoms_mean"], f"{fmt(m['qed_mean'])} ± {fmt(m['qed_sd'])}",
                     f"{fmt(m['sa_mean'])} ± {fmt(m['sa_sd'])}", m.get("ring8_fraction"),
                     m.get("fcd")])
    m = res["methods"]["DT"]
    rows.append(["(training molecules)", None, None, None, None, None, None, None,
                 m["ref_heavy_atoms_mean"], f"{fmt(m['ref_qed_mean'])} ± {fmt(m['ref_qed_sd'])}",
                 f"{fmt(m['ref_sa_mean'])} ± {fmt(m['ref_sa_sd'])}",
                 m.get("ref_ring8_fraction"), None])
    return markdown(["method", "validity", "uniqueness", "unique@1000", "novelty", "IntDiv",
                     "PAINS+Brenk pass", "stopped", "heavy atoms", "QED mean ± sd",
                     "SA mean ± sd", "ring 8+", "FCD (MOSES test)"], rows)


def objective_table(res: dict) -> str:
    names = res["objectives"]
    header = ["method"]
    for n in names:
        tol = fmt(TOLERANCE[n])
        header += [f"{n} top1", f"{n} top10", f"{n} top100", f"{n} MAD", f"{n} Spearman",
                   f"{n} within ±{tol}"]
    rows = []
    for method in METHODS:
        row = [method]
        for n in names:
            o = res["methods"][method]["objectives"][n]
            row += [o["top1"], o["top10"], o["top100"], o["mad"], o["spearman"], o["within_tol"]]
        rows.append(row)
    return markdown(header, rows)


def extrapolation_table(res: dict) -> str | None:
    ex = res["extrapolation"]
    if not ex:
        return None
    rows = [["best of dataset", ex["dataset"]["top1"], ex["dataset"]["top10"], None, None, None,
             None]]
    for method, m in ex["methods"].items():
        rows.append([method, m["top1"], m["top10"], m["mean_achieved"], m["beyond_dataset_best"],
                     m["validity"], m["novelty"]])
    return markdown(["method", "top1", "top10", "mean achieved", "beyond dataset best",
                     "validity", "novelty"], rows)


def targets_table(tasks: dict) -> list[dict]:
    """The project's targets, checked on the DT rows."""
    rows = []
    dts = {t: r["methods"]["DT"] for t, r in tasks.items()}
    if dts:
        for metric, key in (("validity", "validity"), ("uniqueness", "uniqueness"),
                            ("novelty", "novelty")):
            vals = [m[key] for m in dts.values() if m[key] is not None and not math.isnan(m[key])]
            ours = min(vals) if vals else math.nan
            goal = PROJECT_TARGETS[metric]
            rows.append({"metric": f"{metric} (worst task)", "ours": ours,
                         "molgpt": MOLGPT[metric], "target": f">= {goal}",
                         "met": bool(ours >= goal - 1e-12) if math.isfinite(ours) else False})
    for task, m in dts.items():
        names = task.split(",")
        ref = MOLGPT["mad"] if len(names) == 1 else MOLGPT["mad_multi"]
        for n in names:
            o = m["objectives"][n]
            label = f"MAD {n}" if len(names) == 1 else f"MAD {n} ({task} jointly)"
            mad = o["mad"]
            rows.append({"metric": label, "ours": mad, "molgpt": ref.get(n),
                         "target": f"< {ref.get(n)}",
                         "met": bool(math.isfinite(mad) and mad < ref[n]) if n in ref else False})
            floor = tasks[task]["methods"]["no conditioning"]["objectives"][n]["mad"]
            rows.append({"metric": f"{label} below the no-conditioning floor", "ours": mad,
                         "molgpt": None, "target": f"< {fmt(floor)}",
                         "met": bool(math.isfinite(mad) and math.isfinite(floor) and mad < floor)})
            rho = o["spearman"]
            rows.append({"metric": label.replace("MAD", "Spearman"), "ours": rho, "molgpt": None,
                         "target": f">= {PROJECT_TARGETS['spearman']}",
                         "met": bool(math.isfinite(rho) and rho >= PROJECT_TARGETS["spearman"])})
    return rows


def report_task(res: dict, log) -> None:
    task = res["task"]
    log(f"\n## {task}\n")
    ds = res["dataset"]
    built = "reused" if ds["reused"] else f"built in {ds['build_s']:.0f} s"
    log(f"Dataset: {ds['train_molecules']} training / {ds['validation_molecules']} validation "
        f"molecules ({built}).")
    log(f"Targets: {res['targets']['how']}; {res['targets']['per_target']} unfiltered rollouts "
        f"each ({res['targets']['n']} per method). Tolerance: "
        + ", ".join(f"{k} ±{v:g}" for k, v in res["tolerance"].items()) + ".\n")
    log("Training (same budget for both; validation = held-out molecules' trajectories):\n")
    log(training_table(res))
    for kind, label in (("dt", "DT"), ("bc", "BC")):
        ev = res["models"][kind]["eval_trajectory"]
        if ev["still_falling"]:
            log(f"\nnote: {label}'s validation loss was still falling at the end "
                f"({' -> '.join(fmt(x) for x in ev['eval_losses'][-3:])}): it has not "
                "plateaued, so its numbers say little about the method")
    log("\nMolecules (all rollouts, unfiltered):\n")
    log(set_table(res))
    log("\nObjective (top-k over distinct molecules; MAD/Spearman/within against the requested "
        "target; sa: lower is better):\n")
    log(objective_table(res))
    ext = extrapolation_table(res)
    if ext:
        ex = res["extrapolation"]
        log(f"\nBeyond the best: target {ex['target']:.3g} ({ex['rollouts']} rollouts):\n")
        log(ext)
    elif len(res["objectives"]) > 1:
        log("\nBeyond the best: not run for a vector objective (no single 'best').")
    for w in res["warnings"]:
        log(w)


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
        key = _determining(asdict(build_cfg_for(args, task, Path("."))))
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
        report_task(res, log)
    rows = targets_table(tasks)
    log("\n## Targets (DT rows; MolGPT on GuacaMol as published, not the same data)\n")
    log(markdown(["metric", "ours", "MolGPT", "target", "met"],
                 [[r["metric"], r["ours"], r["molgpt"], r["target"], "yes" if r["met"] else "no"]
                  for r in rows]))
    elapsed = time.perf_counter() - t0
    log(f"\n{sum(r['met'] for r in rows)}/{len(rows)} targets met; "
        f"{elapsed / 60:.1f} min (estimate was {sum(est.values()) / 60:.1f} min)")
    out = {
        "mode": args.mode, "command": " ".join([Path(sys.argv[0]).name, *(argv or sys.argv[1:])]),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "torch": torch.__version__, "cpus": os.cpu_count(),
                    "torch_threads": torch.get_num_threads()},
        "tasks": tasks, "reference": {"molgpt_guacamol": MOLGPT,
                                      "project_targets": PROJECT_TARGETS},
        "targets_table": rows, "targets_met": sum(r["met"] for r in rows),
        "targets_total": len(rows), "estimate_s": est, "cost_model": COST,
        "elapsed_s": elapsed,
    }
    write_json_atomic(args.json, out)
    log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
