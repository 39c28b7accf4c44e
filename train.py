#!/usr/bin/env python
"""Train a Decision Transformer offline on a logged trajectory dataset.

    python train.py --dataset data/qed-traj --output_dir runs/qed

With no flags: trains a small model on the embedded default dataset (building it first if
it is missing) for a few minutes (docs/training.md). Every Hugging Face TrainingArguments
flag works (--max_steps, --num_train_epochs, --learning_rate, --per_device_train_batch_size,
--seed, --report_to, --resume_from_checkpoint, ...). Several processes: launch this same
script with `torchrun --nproc_per_node N train.py ...` or `accelerate launch train.py ...`.
The sampling defaults that calibration chooses go to generation_config.json beside the model.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run from a checkout

from dt.generate.config import (CALIBRATION_MOLECULES, DEFAULT_RERANK,  # noqa: E402
                                DEFAULT_SCREEN_DRAWS, GENERATION_CONFIG, save_model_file)
from dt.train.settings import ModelArguments, TrainingDefaults  # noqa: E402
from dt.utils.cli import interrupt_code, output_problem, quiet_interrupts, run, storage_errors  # noqa: E402
from dt.utils.parser import Group, Parser, UsageError, answer_early, usage_error  # noqa: E402

DEFAULT_DATASET = "data/default-traj"
PRESETS = {
    # Long enough for the default dataset's validation loss to stop falling, which the default
    # budget is not (docs/levers.md, "Training to a plateau").
    "plateau": {"max_steps": 10000, "eval_steps": 500, "save_steps": 500},
}


@dataclass
class ScriptArguments:
    """The run: its data, budget and calibration."""

    dataset: str = field(default=DEFAULT_DATASET, metadata={
        "help": "Trajectory dataset: a directory built by data/build_dataset.py or a Hub "
                "dataset id of the same layout. The default is built if it is missing."})
    calibrate_rollouts: int = field(default=CALIBRATION_MOLECULES, metadata={
        "help": "Calibration targets after training: the sampling temperature and guidance "
                "with the lowest calibration error on this many are saved (0: skip). The "
                "temperatures 0.5/0.7/1.0 and, with --return_dropout, the guidance weights "
                "1/2/4 are tried on targets evenly spaced from p05 to p95 of the validation "
                "returns (one objective) or drawn validation molecules' returns (several). "
                "The chosen values go to generation_config.json."})
    target_map: bool = field(default=False, metadata={
        "help": "With calibration: also fit a target map, kept where it lowers the calibration "
                "error significantly. The map (dt.generate.target_map) says which return to "
                "condition on so that the mean achieved value meets a target; it is fitted on "
                "as many more validation returns. Off by default: where it lowers the error it "
                "costs uniqueness and SA, and where the achieved value hardly rises with the "
                "return it is noise (docs/levers.md)."})
    max_minutes: float | None = field(default=None, metadata={
        "help": "Stop training after this many minutes of wall time. The model is saved as "
                "after the last step; for equal-time comparisons and fixed budgets."})
    eval_episodes: int | None = field(default=None, metadata={
        "help": "Evaluate on this many validation episodes, a seeded random subset (default: "
                "all). Evaluation on a large dataset stays cheap so."})
    preset: str | None = field(default=None, metadata={
        "help": "Named budget: 'plateau' trains to a plateau of validation loss. Its values "
                "override --max_steps/--eval_steps/--save_steps.", "choices": [None, "plateau"]})


# What --help shows (the script's own options first); --help_all lists every Trainer flag.
BRIEF = ("dataset", "preset", "max_minutes", "calibrate_rollouts", "target_map", "eval_episodes",
         "init_from", "hidden_size", "n_layer", "n_head", "return_dropout",
         "condition_on_returns", "top_fraction", "output_dir", "overwrite_output_dir",
         "resume_from_checkpoint", "max_steps", "learning_rate", "per_device_train_batch_size",
         "seed")
TRAINER_NOTE = ("Every Hugging Face TrainingArguments flag works too (--num_train_epochs, "
                "--gradient_accumulation_steps, --report_to, ...): --help_all lists them.")


def build_parser(training: type = TrainingDefaults) -> Parser:
    """train.py's command line. ``training``: TrainingDefaults (light: --help before
    transformers loads) or DTTrainingArguments (every Trainer flag)."""
    return Parser("train.py", [Group(ScriptArguments, "the run"),
                               Group(ModelArguments, "the model (ModelArguments)"),
                               Group(training, "training (Hugging Face TrainingArguments)")],
                  description=__doc__.split("\n\n")[0], brief=BRIEF, more=TRAINER_NOTE,
                  answers_help_all=training is not TrainingDefaults)


def trainer_flags() -> set[str]:
    """The flags of Hugging Face's TrainingArguments, read from its source file without
    importing transformers (which loads torch), so that a misspelt flag is answered at once;
    empty when the source cannot be read (the full parser answers then)."""
    import ast
    import importlib.util

    try:
        spec = importlib.util.find_spec("transformers")
        source = Path(next(iter(spec.submodule_search_locations))) / "training_args.py"
        tree = ast.parse(source.read_text(encoding="utf-8"))
        body = next(n for n in tree.body
                    if isinstance(n, ast.ClassDef) and n.name == "TrainingArguments").body
    except (AttributeError, ImportError, OSError, StopIteration, SyntaxError, TypeError,
            ValueError):
        return set()
    names = [n.target.id for n in body
             if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)]
    return {f"--{prefix}{spelling}" for n in names for prefix in ("", "no_")
            for spelling in {n, n.replace("_", "-")}}


if __name__ == "__main__":
    quiet_interrupts()  # Ctrl-C while the imports below load: stop, no traceback
    # --help, and a misspelt flag where the Trainer's flags are known, before torch loads
    known = trainer_flags()
    answer_early(build_parser(), parse=bool(known), tolerate=known)

import transformers  # noqa: E402

from dt.generate.calibration import MAP_MIN_Z, calibrate_on_data  # noqa: E402
from dt.train.prior import PriorError  # noqa: E402
from dt.mdp.scorer import ScoringError  # noqa: E402
from dt.surrogates.surrogate import r2_text  # noqa: E402
from dt.data.corpus import BuildError  # noqa: E402
from dt.data.dataset import load_trajectories  # noqa: E402
from dt.data.builder import BuildConfig, build_dataset  # noqa: E402
from dt.model import MODEL_TYPE  # noqa: E402
from dt.train.trainer import (DTTrainingArguments, TimeBudgetCallback,  # noqa: E402
                         TrainingError, is_main_process, last_checkpoint, train)


def _is_run_dir(path: Path) -> bool:
    """True when ``path`` holds a molDT model (its config.json, or a checkpoint's)."""
    for config in [path / "config.json", *sorted(path.glob("checkpoint-*/config.json"))]:
        try:
            if json.loads(config.read_text(encoding="utf-8")).get("model_type") == MODEL_TYPE:
                return True
        except (OSError, UnicodeDecodeError, ValueError, AttributeError):
            continue
    return False


def output_dir_problem(out: str, overwrite: bool) -> str | None:
    """Why train.py must not write into ``out``, checked before any work, or None: it cannot
    be written (a parent is a file, a read-only place), or it holds files but no molDT model
    and ``overwrite`` (--overwrite_output_dir) is off: its config.json and any other file of
    the names a run writes would be replaced."""
    p = Path(out)
    reason = output_problem(p, directory=True)
    if reason:
        return f"cannot write --output_dir {p}: {reason}"
    if overwrite or not p.is_dir() or not any(p.iterdir()) or _is_run_dir(p):
        return None
    return (f"--output_dir {p} holds files and is not a molDT run directory: pass "
            "--overwrite_output_dir to train into it anyway (its config.json and other files "
            "of the names a run writes are replaced)")


def save_generation_config(output_dir: str | Path) -> Path:
    """Write the model's sampling defaults (calibrated, or training's) from its config.json
    to generation_config.json beside it (dt.generate.config)."""
    meta = json.loads(Path(output_dir, "config.json").read_text(encoding="utf-8"))["metadata"]
    return save_model_file(output_dir, meta, int(meta.get("grammar", {}).get("max_length", 60)))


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


def _check_script_args(script: ScriptArguments) -> str | None:
    """A one-line problem with train.py's own numbers, or None."""
    if script.calibrate_rollouts < 0:
        return (f"--calibrate_rollouts must be at least 0 (0: no calibration), got "
                f"{script.calibrate_rollouts}")
    if script.max_minutes is not None and not script.max_minutes > 0:
        return f"--max_minutes must be positive, got {script.max_minutes:g}"
    return None


@storage_errors
def main(argv: list[str] | None = None) -> int:
    try:  # unknown flags or invalid combinations of TrainingArguments: one line
        script, model_args, args = build_parser(DTTrainingArguments).parse(argv)
    except UsageError as err:
        return usage_error(err)
    bad = (_check_script_args(script) or _check_model_args(model_args)
           or output_dir_problem(args.output_dir, args.overwrite_output_dir))
    if bad:
        print(f"error: {bad}", file=sys.stderr)
        return 2
    if args.max_steps is not None and args.max_steps < 0:
        print(f"note: --max_steps {args.max_steps}: training for --num_train_epochs "
              f"{args.num_train_epochs:g} epochs instead", file=sys.stderr)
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
        callbacks = ([] if script.max_minutes is None
                     else [TimeBudgetCallback(60 * script.max_minutes)])
        if is_main_process():  # an earlier model's sampling defaults are not this one's
            Path(args.output_dir, GENERATION_CONFIG).unlink(missing_ok=True)
        result = train(data, model_args, args, resume_from_checkpoint=resume, callbacks=callbacks)
        calibration = None
        if is_main_process() and script.calibrate_rollouts > 0:
            calibration = calibrate_on_data(result.output_dir, data, script.calibrate_rollouts,
                                            seed=args.seed, target_map=script.target_map)
        if is_main_process():
            save_generation_config(result.output_dir)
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
        stages = dict(result.stage_seconds)
        if calibration and calibration.get("seconds") is not None:
            stages["calibration"] = calibration["seconds"]
        print("time: " + ", ".join(f"{name} {s:.0f} s" for name, s in stages.items()))
        print(f"model saved to {result.output_dir} (loss curve: {result.output_dir}/loss_curve.png)")
    return 0


if __name__ == "__main__":
    run(main)
