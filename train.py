#!/usr/bin/env python
"""Train a Decision Transformer offline on a logged trajectory dataset.

    python train.py --dataset data/qed-traj --output_dir runs/qed

With no flags: trains a small model on the embedded default dataset (building it first if
it is missing) for a few minutes (BENCHMARKS.md, "Main job"). Every Hugging Face TrainingArguments
flag works (--max_steps, --num_train_epochs, --learning_rate, --per_device_train_batch_size,
--seed, --report_to, --resume_from_checkpoint, ...). Several processes: launch this same
script with `torchrun --nproc_per_node N train.py ...` or `accelerate launch train.py ...`.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run from a checkout

from dt.utils.cli import HelpFormatter, interrupt_code, quiet_interrupts, run  # noqa: E402

if __name__ == "__main__":
    quiet_interrupts()  # Ctrl-C while the imports below load: stop, no traceback

import transformers  # noqa: E402
from transformers import HfArgumentParser  # noqa: E402

from dt.generate.calibration import CALIBRATION_MOLECULES, MAP_MIN_Z, calibrate_on_data  # noqa: E402
from dt.train.prior import PriorError  # noqa: E402
from dt.generate.rollout import DEFAULT_RERANK, DEFAULT_SCREEN_DRAWS  # noqa: E402
from dt.mdp.scorer import ScoringError  # noqa: E402
from dt.surrogates.surrogate import r2_text  # noqa: E402
from dt.data.corpus import BuildError  # noqa: E402
from dt.data.dataset import load_trajectories  # noqa: E402
from dt.data.builder import BuildConfig, build_dataset  # noqa: E402
from dt.train.trainer import (DTTrainingArguments, ModelArguments, TimeBudgetCallback,  # noqa: E402
                         TrainingError, is_main_process, last_checkpoint, train)

DEFAULT_DATASET = "data/default-traj"
PRESETS = {
    # Trains to a plateau of validation loss on the default dataset (see README).
    "plateau": {"max_steps": 10000, "eval_steps": 500, "save_steps": 500},
}


@dataclass
class ScriptArguments:
    dataset: str = field(default=DEFAULT_DATASET, metadata={
        "help": "Trajectory dataset: a directory built by data/build_dataset.py or a Hub "
                "dataset id of the same layout. The default is built if it is missing."})
    calibrate_rollouts: int = field(default=CALIBRATION_MOLECULES, metadata={
        "help": "After training, choose the default sampling temperature (0.5/0.7/1.0) and, "
                "with --return_dropout, the guidance weight (1/2/4) by the calibration error "
                "on this many targets (one objective: evenly spaced from p05 to p95 of the "
                "validation returns; several: drawn validation molecules' returns), and "
                "record as many validation molecules' likelihoods for generate.py "
                "--reject_unlikely (0: skip)."})
    target_map: bool = field(default=False, metadata={
        "help": "With calibration: also fit the target map (which return to condition on so "
                "that the mean achieved value meets a target, dt.generate.target_map) on as many more "
                "validation returns, and save it when it lowers the calibration error "
                "significantly. Off by default: on logP it lowered MAD by 12%% but cost "
                "uniqueness and SA; on the main job's QED it was noise (BENCHMARKS.md)."})
    max_minutes: float | None = field(default=None, metadata={
        "help": "Stop training after this many minutes of wall time (the model is saved as "
                "after the last step); for equal-time comparisons and fixed budgets."})
    eval_episodes: int | None = field(default=None, metadata={
        "help": "Evaluate on this many validation episodes (a seeded random subset), so that "
                "evaluation on a large dataset stays cheap. Default: all of them."})
    preset: str | None = field(default=None, metadata={
        "help": "Named budget: 'plateau' trains to a plateau of validation loss (its values "
                "override --max_steps/--eval_steps/--save_steps).", "choices": [None, "plateau"]})


def _calibration_line(what: str, symbol: str, sweep: dict, calibration: dict) -> str:
    """One line: the chosen value and each candidate's mean |achieved - target| on the
    validation targets, in the objective's units (one objective) or in training sd, with
    the realism checks a candidate failed in brackets."""
    names, scale = calibration["names"], calibration["scale"]
    if len(names) == 1:
        unit = f"mean |achieved - target| {names[0]}"
        errs = {k: v * scale[0] for k, v in sweep["mad"].items()}
    else:
        unit = "mean |achieved - target| in training sd, averaged over objectives"
        errs = sweep["mad"]
    checks = sweep.get("checks", {})

    def failed(k) -> str:
        bad = checks.get(k, {}).get("failed")
        return f" [fails {'+'.join(bad)}]" if bad else ""
    return (f"{what} {sweep['best']} ({unit}: "
            + ", ".join(f"{symbol}={k}: {v:.3f}{failed(k)}" for k, v in errs.items()) + ")")


def _map_line(calibration: dict) -> str:
    """One line: whether the target map was kept, with the error with and without it."""
    fit = calibration["target_map"]
    if fit["mad"] is None:
        return "target map: none (the achieved value does not rise with the return)"
    scale = calibration["scale"][0] if len(calibration["names"]) == 1 else 1.0
    verdict = "kept" if fit["map"] is not None else "not kept"
    return (f"target map {verdict} (calibration error {fit['baseline'] * scale:.3f} without, "
            f"{fit['mad'] * scale:.3f} with: {fit['z']:.1f} standard errors; kept above "
            f"{MAP_MIN_Z:g})")


def _check_model_args(m: ModelArguments) -> str | None:
    """A one-line complaint about a model argument outside its meaning, or None."""
    for name in ("hidden_size", "n_layer", "n_head", "context_steps"):
        if getattr(m, name) < 1:
            return f"--{name} must be at least 1, got {getattr(m, name)}"
    for name in ("dropout", "attn_dropout", "return_dropout", "objective_dropout"):
        if getattr(m, name) is not None and not 0 <= getattr(m, name) < 1:  # None: default
            return f"--{name} must lie in [0, 1), got {getattr(m, name)}"
    if m.return_lr_scale is not None and not m.return_lr_scale > 0:
        return f"--return_lr_scale must be positive, got {m.return_lr_scale}"
    if m.hidden_size % m.n_head:
        return f"--hidden_size ({m.hidden_size}) must be divisible by --n_head ({m.n_head})"
    return None


def stale_default_note(objectives: dict) -> str | None:
    """A note when the default dataset (its ``objectives.json``) was built with other reward
    forms than a default build gives now (before --rewards auto: dense QED), else None."""
    from dt.mdp.objectives import DEFAULT_REWARDS, ObjectiveError, ObjectiveSet

    default = BuildConfig()
    try:
        theirs = ObjectiveSet.from_json(objectives)
        rewards = default.rewards or DEFAULT_REWARDS
        ours = ObjectiveSet.parse(default.objective, rewards=rewards)
    except ObjectiveError:
        return None
    if theirs.objectives != ours.objectives or theirs.forms == ours.forms:
        return None
    return (f"note: {DEFAULT_DATASET} has {theirs.rewards} rewards; a default build now gives "
            f"{ours.rewards} ones (--rewards {rewards}), which condition better: "
            f"python data/build_dataset.py --overwrite rebuilds it")


def main(argv: list[str] | None = None) -> int:
    parser = HfArgumentParser((ScriptArguments, ModelArguments, DTTrainingArguments),
                              description=__doc__.split("\n\n")[0],
                              formatter_class=HelpFormatter)
    try:
        script, model_args, args = parser.parse_args_into_dataclasses(args=argv)
    except ValueError as err:  # unknown flags or invalid combinations of TrainingArguments
        print(f"error: {str(err).splitlines()[0]}", file=sys.stderr)
        return 2
    bad = _check_model_args(model_args)
    if bad:
        print(f"error: {bad}", file=sys.stderr)
        return 2
    if args.max_steps is not None and args.max_steps < 0:
        print(f"note: --max_steps {args.max_steps}: training for --num_train_epochs "
              f"{args.num_train_epochs:g} epochs instead", file=sys.stderr)
    if not sys.stderr.isatty() and not any(a.startswith("--disable_tqdm") for a in argv or sys.argv):
        args.disable_tqdm = True  # a log file gets Trainer's logged lines, not a bar's redraws
    if not sys.stderr.isatty():  # nor the bars of loading a dataset and saving a model
        import datasets

        datasets.disable_progress_bars()
        transformers.utils.logging.disable_progress_bar()
    transformers.logging.set_verbosity_error()  # keep the console to the progress bar
    if script.preset:
        for k, v in PRESETS[script.preset].items():
            setattr(args, k, v)
    try:
        if script.dataset == DEFAULT_DATASET and not Path(DEFAULT_DATASET).exists():
            if is_main_process():
                print(f"building the default dataset into {DEFAULT_DATASET} ...")
                build_dataset(BuildConfig(out=DEFAULT_DATASET))
            else:
                raise BuildError(f"build {DEFAULT_DATASET} before a multi-process launch")
        data = load_trajectories(script.dataset)
        if script.dataset == DEFAULT_DATASET:
            stale = stale_default_note(data.meta.objectives)
            if stale:
                print(stale, file=sys.stderr)
        if script.eval_episodes is not None and data.validation is not None:
            data.validation = data.validation.sample(script.eval_episodes, seed=args.seed)
        resume = args.resume_from_checkpoint
        if resume == "last":
            resume = last_checkpoint(args.output_dir)
            if resume is None:
                raise BuildError(f"--resume_from_checkpoint last: no checkpoint in {args.output_dir}")
        callbacks = [TimeBudgetCallback(60 * script.max_minutes)] if script.max_minutes else []
        result = train(data, model_args, args, resume_from_checkpoint=resume, callbacks=callbacks)
        calibration = None
        if is_main_process() and script.calibrate_rollouts > 0:
            calibration = calibrate_on_data(result.output_dir, data, script.calibrate_rollouts,
                                            seed=args.seed, target_map=script.target_map)
    except (BuildError, TrainingError, PriorError, ValueError, ScoringError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        print(f"interrupted: what was saved so far is in {args.output_dir} "
              "(--resume_from_checkpoint last goes on from the newest checkpoint)", file=sys.stderr)
        return interrupt_code(err)
    if is_main_process():
        ev = result.eval
        print(f"weights: {result.init}")
        print(f"trained {result.parameters:,} parameters for {result.steps} steps "
              f"({result.train_runtime_s:.0f} s, {result.tokens_per_s:,.0f} tokens/s)")
        if ev:
            print(f"validation: loss {ev.get('eval_loss', float('nan')):.4f}, accuracy "
                  f"{ev.get('eval_accuracy', float('nan')):.3f}, STOP accuracy "
                  f"{ev.get('eval_stop_accuracy', float('nan')):.3f}")
        if calibration and calibration["temperature"]:
            print(_calibration_line("sampling temperature", "T", calibration["temperature"],
                                    calibration))
            if calibration["temperature"]["extended"]:
                print(f"  (the best temperature was the highest tried: the grid was extended "
                      f"{calibration['temperature']['extended']} time(s))")
            if calibration["temperature"]["at_lower_edge"]:
                print("  (the best temperature is the lowest tried; colder sampling is not "
                      "tried: it trades diversity for calibration)")
        if calibration and calibration["guidance"]:
            print(_calibration_line("guidance weight", "w", calibration["guidance"], calibration))
        if calibration and calibration["target_map"]:
            print(_map_line(calibration))
        if result.surrogate is not None:
            print(f"surrogate screen: {r2_text(result.surrogate['validation'])} (generate.py "
                  f"keeps the best of {DEFAULT_RERANK} rollouts a compound by it, up to "
                  f"{DEFAULT_RERANK * DEFAULT_SCREEN_DRAWS} where they miss; --rerank 1 turns "
                  "it off)")
        print(f"model saved to {result.output_dir} (loss curve: {result.output_dir}/loss_curve.png)")
    return 0


if __name__ == "__main__":
    run(main)
