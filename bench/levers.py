#!/usr/bin/env python
"""The levers of issue 10 side by side on one task: prior, guidance, masks, filters.

    python bench/levers.py --task qed --dataset data/default-traj --steps 1200 \
        --settings scratch,prior,prior_rd --json bench/out/levers-qed.json

For each training setting a model is trained on ``--dataset`` with the same budget and
calibrated as train.py does (temperature, guidance):

  scratch     from scratch (--init_from none)
  prior       fine-tuned from the shipped prior (priors/moses, or --prior)
  prior_rd    the same with --return_dropout 0.1 (so that guidance can be used)
  prior_rd_lr10  the same with the return input's learning rate x10 (--return_lr_scale 10)

Each trained model is then sampled under several sampling settings, on the same target
sweep (``--targets`` values evenly from p05 to p95 of the training returns, ``--per_target``
rollouts each):

  default          the calibrated defaults (temperature; guidance w for prior_rd; the
                   target map, when calibration kept one)
  no target map    the same, conditioned on the target itself (dt.generate.target_map)
  w=0/1/2/4        guidance weights (prior_rd only; w=0 is the unconditional policy)
  filters          only compounds passing PAINS+Brenk are kept (resampled, up to 4x)
  filters rings    only compounds whose rings all have sizes the corpus has (resampled)

Every row reports training wall time and validation loss, calibration MAD and Spearman,
the drift figures (SA and QED means, PAINS+Brenk pass rate, share of molecules with a ring
of 8+ atoms), FCD against ``--fcd_reference`` MOSES test molecules, and for the resampling
rows how many rollouts were drawn per kept compound. A "data" row gives the same figures
for as many training molecules (the floor of FCD at this sample size).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from dt.chem import metrics# noqa: E402
from dt.generate.calibration import calibrate_on_data  # noqa: E402
from dt.generate.config import CALIBRATION_MOLECULES  # noqa: E402
from dt.chem.molecules import to_mol  # noqa: E402
from dt.utils.cli import machine_line  # noqa: E402
from dt.data.corpus import sample_smiles  # noqa: E402
from dt.utils.files import write_text_atomic  # noqa: E402
from dt.chem.scores import LOWER_IS_BETTER  # noqa: E402
from dt.train.prior import DEFAULT_PRIOR  # noqa: E402
from dt.generate.policy import Policy  # noqa: E402
from dt.generate.config import GenerationConfig  # noqa: E402
from dt.generate.rollout import rollout  # noqa: E402
from dt.mdp.scorer import Scorer, default_workers  # noqa: E402
from dt.data.dataset import load_trajectories  # noqa: E402
from dt.train.trainer import DTTrainingArguments, ModelArguments, train  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SETTINGS = {
    "scratch": {"init_from": "none"},
    "prior": {"init_from": "PRIOR"},
    "prior_rd": {"init_from": "PRIOR", "return_dropout": 0.1},
    "prior_rd_lr10": {"init_from": "PRIOR", "return_dropout": 0.1, "return_lr_scale": 10.0},
}


def evaluate(smiles, achieved, targets, name, fcd_ref, extra=None) -> dict:
    prof = metrics.drift_profile(smiles, max_molecules=None)
    cal = metrics.calibration(targets, achieved, 0.05) if targets is not None else {}
    return {"n": len(smiles), "validity": metrics.validity(smiles),
            "uniqueness": metrics.uniqueness(smiles),
            "mad": cal.get("mad", math.nan), "spearman": cal.get("spearman", math.nan),
            "mean_achieved": float(np.nanmean(achieved)) if achieved is not None else math.nan,
            **{k: prof[k] for k in ("sa_mean", "qed_mean", "pass_all", "ring8_fraction")},
            "fcd": metrics.fcd(smiles, fcd_ref), **(extra or {})}


def draw(policy, targets, cfg, scorer, accept=None, cap: int = 4) -> tuple[list, int]:
    """Rollouts for every target row; with ``accept``, resample rejected ones (up to ``cap``
    rounds) and keep the first accepted per row. Returns (rollouts, drawn)."""
    res = rollout(policy, targets, cfg, scorer)
    drawn = len(res)
    if accept is None:
        return res, drawn
    kept = [r if accept(r) else None for r in res]
    for k in range(1, cap):
        missing = [i for i, r in enumerate(kept) if r is None]
        if not missing:
            break
        more = rollout(policy, targets[missing], replace(cfg, seed=cfg.seed + 7919 * k), scorer)
        drawn += len(more)
        for i, r in zip(missing, more):
            if accept(r):
                kept[i] = r
    rows = [i for i, r in enumerate(kept) if r is not None]
    return [kept[i] for i in rows], drawn


def trained_model(args, setting: str, load, calibrate, n_train: int) -> tuple[str, Path]:
    """Train (or with --reuse, reuse) the model of one setting; (row label, its directory,
    which holds levers_train.json)."""
    spec = dict(SETTINGS[setting])
    if spec.get("init_from") == "PRIOR":
        spec["init_from"] = args.prior
    label = setting + (f" {n_train // 1000}k" if args.train_molecules else "")
    model_dir = Path(args.models_dir) / f"{args.task}-{label.replace(' ', '-')}"
    t0 = time.perf_counter()
    if not (args.reuse and (model_dir / "levers_train.json").is_file()):
        targs = DTTrainingArguments(output_dir=str(model_dir), max_steps=args.steps,
                                    eval_steps=args.steps // 4, save_strategy="no",
                                    disable_tqdm=True, report_to="none", seed=args.seed,
                                    logging_steps=50)
        result = train(load(), ModelArguments(**spec), targs)
        calibrate(model_dir)
        train_info = {"train_s": result.train_runtime_s, "wall_s": time.perf_counter() - t0,
                      "eval_loss": result.eval.get("eval_loss"), "init": result.init,
                      "parameters": result.parameters}
        write_text_atomic(model_dir / "levers_train.json", json.dumps(train_info))
    elif args.recalibrate:
        calibrate(model_dir)
    return label, model_dir


def existing_model(args, calibrate) -> tuple[str, Path]:
    """--model: a checkpoint trained elsewhere (train.py), copied into --models_dir (so
    that --recalibrate never touches the original) with a levers_train.json read from its
    training log: (row label, the copy)."""
    src = Path(args.model)
    label = f"model {src.name}"
    model_dir = Path(args.models_dir) / f"{args.task}-model-{src.name}"
    if not (args.reuse and (model_dir / "levers_train.json").is_file()):
        if model_dir.exists():
            shutil.rmtree(model_dir)
        shutil.copytree(src, model_dir, ignore=shutil.ignore_patterns("checkpoint-*"))
        log = [json.loads(line) for line in
               (src / "training_log.jsonl").read_text().splitlines() if line.strip()]
        evals = [r["eval_loss"] for r in log if "eval_loss" in r]
        runtime = [r["train_runtime"] for r in log if "train_runtime" in r]
        write_text_atomic(model_dir / "levers_train.json", json.dumps({
            "train_s": runtime[-1] if runtime else None,
            "eval_loss": evals[-1] if evals else None, "source": str(src)}))
    if args.recalibrate:
        calibrate(model_dir)
    return label, model_dir


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="qed")
    ap.add_argument("--dataset", default="data/default-traj")
    ap.add_argument("--settings", default="scratch,prior,prior_rd")
    ap.add_argument("--prior", default=str(DEFAULT_PRIOR))
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--train_molecules", type=int, default=None,
                    help="train on a seeded subset of this many training episodes (a data-"
                         "scale row from one larger dataset); the label gets its size")
    ap.add_argument("--targets", type=int, default=7)
    ap.add_argument("--per_target", type=int, default=48)
    ap.add_argument("--fcd_reference", type=int, default=2000)
    ap.add_argument("--test_corpus", default=str(ROOT.parent / "shared/data/moses_test.csv.gz"))
    ap.add_argument("--models_dir", default="bench/out/levers")
    ap.add_argument("--model", default=None,
                    help="evaluate this trained checkpoint (train.py's output, e.g. "
                    "runs/default) instead of training --settings; it is copied into "
                    "--models_dir first, and --recalibrate recalibrates the copy")
    ap.add_argument("--reuse", action="store_true", help="reuse trained models of the same name")
    ap.add_argument("--target_map", action="store_true",
                    help="calibrate as train.py --target_map does (fit the target map, kept "
                    "when significant); the 'no target map' variant then shows the difference")
    ap.add_argument("--recalibrate", action="store_true",
                    help="with --reuse: choose the sampling defaults of reused models again")
    ap.add_argument("--calibrate", type=int, default=CALIBRATION_MOLECULES,
                    help="calibration targets of the sampling defaults, as train.py "
                    "--calibrate_rollouts")
    ap.add_argument("--variants", default="all", help="sampling variants to run, comma-"
                    "separated (default, w, filters pains,brenk, "
                    "filters rings) or all")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.model and not (Path(args.model) / "training_log.jsonl").is_file():
        ap.error(f"--model {args.model}: not a checkpoint written by train.py "
                 "(no training_log.jsonl)")

    def load():
        d = load_trajectories(args.dataset)
        if args.train_molecules:
            d.train = d.train.sample(args.train_molecules, seed=args.seed)
        return d
    data = load()
    fcd_ref = sample_smiles(args.test_corpus, args.fcd_reference, args.seed)
    train_ret = data.train.returns[:, 0].astype(np.float64)
    levels = np.quantile(train_ret, np.linspace(0.05, 0.95, args.targets))
    targets = np.repeat(levels, args.per_target)[:, None]
    lower = args.task in LOWER_IS_BETTER
    rng = np.random.default_rng(args.seed)
    ref_rows = rng.choice(len(data.train), len(targets), replace=False)

    def calibrate(model_dir: Path) -> None:  # as train.py does, on the validation split
        calibrate_on_data(model_dir, data, args.calibrate, seed=args.seed,
                          target_map=args.target_map)
    rows = {"data (training molecules)": evaluate(
        [data.train.smiles[i] for i in ref_rows], None, None, args.task, fcd_ref)}
    out = {"task": args.task, "dataset": args.dataset, "steps": args.steps,
           "targets": levels.tolist(), "per_target": args.per_target,
           "machine": machine_line(), "rows": rows,
           "lower_is_better": lower}
    json_path = Path(args.json or f"bench/out/levers-{args.task}.json")
    json_path.parent.mkdir(parents=True, exist_ok=True)
    if json_path.is_file():  # rows of earlier runs into the same file are kept
        rows.update({k: v for k, v in json.loads(json_path.read_text())["rows"].items()
                     if k not in rows})
    for setting in ([None] if args.model else args.settings.split(",")):
        if setting is None:  # a trained checkpoint, read only (recalibrated as a copy)
            label, model_dir = existing_model(args, calibrate)
        else:
            label, model_dir = trained_model(args, setting, load, calibrate, len(data.train))
        train_info = json.loads((model_dir / "levers_train.json").read_text())
        policy = Policy.load(model_dir)
        sampling = policy.metadata.get("sampling", {})
        train_info.update(temperature=sampling.get("temperature"), guidance=sampling.get("guidance"))
        variants: dict[str, tuple[GenerationConfig, object]] = {
            "default": (GenerationConfig(seed=args.seed), None)}
        if policy.model.has_null_return:
            for w in (0.0, 1.0, 2.0, 4.0):
                variants[f"w={w:g}"] = (GenerationConfig(seed=args.seed, guidance=w), None)
        if policy.target_map is not None:
            variants["no target map"] = (GenerationConfig(seed=args.seed, target_map=False), None)
        variants["filters pains,brenk"] = (GenerationConfig(seed=args.seed),
                                           lambda r: metrics.passes_filters(to_mol(r.smiles)))
        if policy.grammar.ring_sizes:  # the same check as generate.py --filters rings
            variants["filters rings"] = (GenerationConfig(seed=args.seed),
                                         lambda r: not policy.limits.foreign_rings(r.smiles))
        if args.variants != "all":
            wanted = {v.strip() for v in args.variants.split(",")}
            variants = {k: v for k, v in variants.items()
                        if k in wanted or (k.startswith("w=") and "w" in wanted)}
        with Scorer(policy.objectives, workers=default_workers()) as scorer:
            for name, (cfg, accept) in variants.items():
                t1 = time.perf_counter()
                res, drawn = draw(policy, targets, cfg, scorer, accept)
                kept_targets = np.array([r.target[0] for r in res])
                achieved = np.array([r.achieved[0] for r in res])
                row = evaluate([r.smiles for r in res], achieved, kept_targets, args.task,
                               fcd_ref, {"drawn_per_kept": drawn / max(len(res), 1),
                                         "rollout_s": time.perf_counter() - t1, **train_info})
                rows[f"{label} / {name}"] = row
                print(f"{label} / {name}: " + ", ".join(
                    f"{k} {v:.3f}" for k, v in row.items() if isinstance(v, float)), flush=True)
                write_text_atomic(json_path, json.dumps(out, indent=1))
    print(table(out))
    return 0


def table(out: dict) -> str:
    cols = [("train s", "train_s", 0), ("val loss", "eval_loss", 3), ("MAD", "mad", 3),
            ("Spearman", "spearman", 2), ("SA", "sa_mean", 2), ("QED", "qed_mean", 3),
            ("PAINS+Brenk", "pass_all", 2), ("ring 8+", "ring8_fraction", 3),
            ("FCD", "fcd", 1), ("drawn/kept", "drawn_per_kept", 2), ("uniq", "uniqueness", 3)]
    lines = ["| setting | " + " | ".join(c[0] for c in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for name, row in out["rows"].items():
        cells = []
        for _, key, digits in cols:
            v = row.get(key)
            cells.append("" if v is None or (isinstance(v, float) and math.isnan(v))
                         else f"{v:.{digits}f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
