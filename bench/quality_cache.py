"""The quality bench's datasets and models: each built or trained once per configuration, in a
directory named by a hash of what determines it, and reused after (``bench/quality.py
--reuse``; a dataset is reused whenever its build config matches)."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import asdict
from pathlib import Path

from dt.mdp.objectives import DEFAULT_REWARDS, is_spec_file
from dt.generate.report import json_safe, write_json

ROOT = Path(__file__).resolve().parent.parent
BC_FRACTION = 0.10  # behaviour cloning on the best 10% of training trajectories


def slug(task: str) -> str:
    return task.replace(",", "+")


def config_hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


# ----------------------------------------------------------------------------- set-up


def build_cfg_for(args, task: str, out: Path):
    from dt.data.corpus import DEFAULT_CORPUS
    from dt.data.builder import BuildConfig
    return BuildConfig(input=args.corpus or str(DEFAULT_CORPUS), objective=task, out=str(out),
                       max_molecules=args.molecules, workers=args.workers, seed=args.seed,
                       val_fraction=0.05, progress=not args.no_progress, overwrite=True)


def determining(config: dict) -> dict:
    """The build-config entries the data depends on (not where it went or how many workers)."""
    # the engine and its address do not change the rows either (and build.json leaves them out)
    out = {k: v for k, v in config.items() if k not in ("out", "workers", "progress",
                                                        "overwrite", "chunk_size", "shard_rows",
                                                        "engine", "address")}
    if out.get("augment") == 1:  # what builds before --augment was retired recorded
        del out["augment"]
    if out.get("rewards") == "dense":  # the default, and what builds before the option had
        del out["rewards"]
    elif out.get("rewards", "") is None and not is_spec_file(str(out.get("objective", ""))):
        out["rewards"] = DEFAULT_REWARDS  # what an unset --rewards means for named objectives
    path = Path(out.get("input", ""))
    if path.is_absolute() and path.is_relative_to(ROOT):  # the same key on another checkout
        out["input"] = str(path.relative_to(ROOT))
    return out


def ensure_dataset(args, task: str, log) -> tuple[Path, dict]:
    from dt.data.builder import build_dataset
    probe = build_cfg_for(args, task, Path("."))
    key = determining(asdict(probe))
    out = args.work_dir / "datasets" / f"{slug(task)}-{config_hash(key)}"
    cfg = build_cfg_for(args, task, out)
    info = {"dir": str(out), "config": key, "reused": False, "build_s": 0.0}
    build_json = out / "build.json"
    if build_json.is_file():
        try:
            if determining(json.loads(build_json.read_text()).get("config", {})) == key:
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
    from dt.train.trainer import PRIOR_LEARNING_RATE, SCRATCH_DROPOUT, SCRATCH_LEARNING_RATE
    return {"dataset": dataset_info["config"], "kind": kind, "steps": args.steps,
            "eval_steps": args.eval_steps, "patience": args.patience if kind == "bc" else 0,
            "batch_size": args.batch_size,
            "hidden_size": args.hidden_size, "n_layer": args.n_layer, "n_head": args.n_head,
            "seed": args.seed, "calibrate": args.calibrate,
            # the targets' scheme (dt.generate.calibration.calibration_targets) since commit 888464d
            "calibration": "one objective: evenly p05..p95; several: drawn validation rows",
            # train()'s unset dropout and learning rate since commit 2cb7207 (dt.train.trainer)
            "fine_tuning": f"the prior's dropout, lr {PRIOR_LEARNING_RATE:g}; from scratch "
                           f"dropout {SCRATCH_DROPOUT:g}, lr {SCRATCH_LEARNING_RATE:g}",
            "selection": f"top {BC_FRACTION:g}, lower-is-better aware" if kind == "bc" else "all"}


def ensure_model(args, task: str, data, dataset_info: dict, kind: str, log) -> dict:
    """Train (or reuse) the DT (kind 'dt') or BC (kind 'bc') model; calibrate it."""
    from transformers import EarlyStoppingCallback

    from dt.generate.calibration import CALIBRATION_RULE, calibrate_on_data
    from dt.generate.evaluation import eval_trajectory
    from dt.train.trainer import DTTrainingArguments, ModelArguments, train

    key = training_key(args, dataset_info, kind)
    out = args.models_dir / f"{slug(task)}-{kind}-{config_hash(key)}"
    record_path = out / "bench_quality.json"
    if args.reuse and record_path.is_file() and (out / "model.safetensors").is_file():
        try:
            record = json.loads(record_path.read_text())
        except (OSError, json.JSONDecodeError):
            record = {}
        if record.get("key") == json_safe(key):
            log(f"  {kind}: reusing {out} (trained {record['train']['steps']} steps)")
            if (kind == "dt" and args.calibrate > 0
                    and record.get("calibration_rule") != CALIBRATION_RULE):
                # calibration changed, not the weights: choose the sampling defaults again (the
                # target-blind BC has none to choose)
                log(f"  {kind}: recalibrating ({CALIBRATION_RULE})")
                record["calibration"] = json_safe(calibrate_on_data(
                    out, data, args.calibrate, seed=args.seed))
                record["calibration_rule"] = CALIBRATION_RULE
                write_json(record_path, record)
            return {**record, "dir": str(out), "reused": True}
    # BC: the top 10% by return, low SA counting as better (train()'s one selection)
    model_args = ModelArguments(hidden_size=args.hidden_size, n_layer=args.n_layer,
                                n_head=args.n_head, condition_on_returns=kind == "dt",
                                top_fraction=BC_FRACTION if kind == "bc" else 1.0)
    # Early stopping keeps the BC model (10% of the data) from overfitting for most of its
    # budget. The DT trains every step: fine-tuned from the prior, its validation loss (next
    # action) is flat from the first validation on while the conditioning is still being
    # learned, so early stopping would keep a model that has hardly learned the return.
    stopping = args.patience > 0 and kind == "bc"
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
        calibration = calibrate_on_data(out, data, args.calibrate, seed=args.seed)
    record = {"key": key, "train": {**asdict(result), "wall_s": wall},
              "eval_trajectory": eval_trajectory(out / "training_log.jsonl"),
              "calibration": calibration, "calibration_rule": CALIBRATION_RULE}
    write_json(record_path, record)
    return {**json_safe(record), "dir": str(out), "reused": False}
