#!/usr/bin/env python
"""Online RL on molDT's edit MDP against an oracle budget: REINFORCE, A2C, PPO, REINVENT from the
shipped prior, or the online fine-tuning of a trained Decision Transformer (dt-online, the Online
Decision Transformer recipe).

    python online.py --method reinforce --objective qed --budget 5000 --out runs/online-qed --seed 0
    python online.py --method ppo --objective qed,logp --budget 10000 --out runs/ppo-multi
    python online.py --method dt-online --model runs/default --objective qed --budget 1000 --out runs/odt
    python online.py --method reinvent --objective qed --budget 5000 --out runs/reinvent-qed
    python online.py --method a2c --help        # the flags of one method

The budget counts oracle calls: distinct molecules scored (each new partial molecule an
episode passes through is one; see dt/online/env.py; reinvent's prior reads no objective, so only
its finished molecules are scored). --out receives best.csv (the best compounds,
with descriptors), oracle_calls.csv (every call: index, SMILES, score), top10.png (the mean of
the 10 best against oracle calls) and summary.json; dt-online also writes model/, the fine-tuned
checkpoint (generate.py --model OUT/model samples it), and so does reinvent (its agent, a
return-free model). The same seed gives the same output.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run from a checkout

from dt.utils.cli import (HelpFormatter, OneLineParser, UsageError, parse_bool,  # noqa: E402
                    quiet_interrupts, run)

if __name__ == "__main__":
    quiet_interrupts()  # Ctrl-C while the imports below load: stop, no traceback

from dt.online.agents import METHODS, method_module  # noqa: E402
from dt.utils.files import unwritable_dir_reason  # noqa: E402

DEFAULT_METHOD = "ppo"
ENV_STEPS_PER_CALL = 100  # the default cap on environment steps: this many per budgeted call


@dataclass
class OnlineArguments:
    """What to optimise, with which method and budget, and where to write (the method's own
    settings are its Args dataclass: --method X --help lists them)."""

    method: str = field(default=DEFAULT_METHOD, metadata={
        "help": "reinforce (with a learned baseline), a2c (advantage actor-critic with an "
                "entropy bonus), ppo (sb3-contrib MaskablePPO), reinvent (the shipped prior "
                "fine-tuned by REINVENT's augmented likelihood, one oracle call per finished "
                "molecule) or dt-online (online fine-tuning of a trained DT, --model).",
        "choices": list(METHODS)})
    objective: str = field(default="qed", metadata={
        "help": "As for build_dataset.py: a score name (qed), several (qed,logp: the reward is "
                "their sum, sa counted negatively), similarity=SMILES, or a .json/.toml spec."})
    budget: int = field(default=5000, metadata={
        "help": "Oracle calls: distinct molecules scored, intermediate ones included."})
    out: str = field(default="runs/online", metadata={"help": "Output directory."})
    seed: int = field(default=0, metadata={"help": "Seed: the same seed gives the same output."})
    start: str | None = field(default=None, metadata={
        "help": "Start fragment SMILES: every molecule begins with it (as generate.py --start)."})
    grammar: str | None = field(default=None, metadata={
        "help": "A dataset directory or model checkpoint whose grammar to use (default: the "
                "shipped prior's, priors/moses; dt-online: its --model's)."})
    max_steps: int | None = field(default=None, metadata={
        "help": "Actions per episode, start fragment included (default: the grammar's max "
                "length + 1)."})
    max_env_steps: int | None = field(default=None, metadata={
        "help": f"Stop after this many environment steps even if the budget is not spent (a "
                f"policy that only remakes molecules already scored spends none; default "
                f"{ENV_STEPS_PER_CALL} x --budget)."})
    top: int = field(default=100, metadata={"help": "Compounds in best.csv."})
    progress: bool = field(default=True, metadata={"help": "A progress bar (true/false)."})




def _add_fields(parser: argparse.ArgumentParser, cls: type, title: str) -> None:
    """One flag per field of dataclass ``cls`` (its help from the field's metadata)."""
    group = parser.add_argument_group(title)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        if typing.get_origin(kind) in (typing.Union, types.UnionType):  # X | None
            kind = next(a for a in typing.get_args(kind) if a is not type(None))
        convert = parse_bool if kind is bool else kind
        group.add_argument(f"--{f.name}", type=convert, default=f.default,
                           choices=f.metadata.get("choices"), help=f.metadata.get("help"),
                           metavar=None if f.metadata.get("choices") else kind.__name__.upper())


def parse(argv: list[str] | None) -> tuple[OnlineArguments, object]:
    """(OnlineArguments, the method's Args) from the command line; UsageError if bad."""
    pre = OneLineParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--method", default=DEFAULT_METHOD, choices=list(METHODS))
    known, _ = pre.parse_known_args(argv)
    method_args = method_module(known.method).Args
    clash = {f.name for f in dataclasses.fields(OnlineArguments)} & {
        f.name for f in dataclasses.fields(method_args)}
    assert not clash, f"flags defined twice: {clash}"
    parser = OneLineParser(description=__doc__.split("\n\n")[0], formatter_class=HelpFormatter,
                     allow_abbrev=False, epilog="Each method has its own flags: "
                     + ", ".join(f"--method {m} --help" for m in METHODS) + ".")
    _add_fields(parser, OnlineArguments, "run")
    _add_fields(parser, method_args,
                f"{known.method} ({METHODS[known.method].replace('.', '/')}.py)")
    ns = vars(parser.parse_args(argv))
    names = {f.name for f in dataclasses.fields(OnlineArguments)}
    return (OnlineArguments(**{k: v for k, v in ns.items() if k in names}),
            method_args(**{k: v for k, v in ns.items() if k not in names}))


def _fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    try:
        args, method_args = parse(argv)
        if args.budget < 1:
            raise UsageError(f"--budget must be at least 1 oracle call, got {args.budget}")
        if args.top < 1:
            raise UsageError(f"--top must be at least 1, got {args.top}")
        if args.max_env_steps is not None and args.max_env_steps < 1:
            raise UsageError(f"--max_env_steps must be at least 1, got {args.max_env_steps}")
        method_args.check()
    except (UsageError, ValueError) as err:
        return _fail(str(err))
    out = Path(args.out)
    problem = unwritable_dir_reason(out)
    if problem:
        return _fail(f"cannot write --out {out}: {problem}")

    from dt.online.env import EnvError, MolEditEnv, Oracle, load_grammar
    from dt.mdp.objectives import ObjectiveError, ObjectiveSet
    from dt.online import outputs as report
    from dt.generate.outputs import write_csv
    from dt.generate.report import write_json
    from dt.online.agents import Budget

    module = method_module(args.method)
    try:
        oracle = Oracle(ObjectiveSet.parse(args.objective))
        source = args.grammar
        if source is None and hasattr(module, "grammar_source"):
            source = module.grammar_source(method_args)  # dt-online: its model's grammar
        grammar = load_grammar(source)

        def make_env() -> MolEditEnv:
            return MolEditEnv(oracle=oracle, grammar=grammar, start=args.start,
                              max_steps=args.max_steps, illegal_action="raise")
        env = make_env()  # a bad start fragment or max_steps fails here, before any work
        if hasattr(module, "check_env"):
            module.check_env(method_args, env)  # dt-online: the model fits the objective
    except (ObjectiveError, EnvError) as err:
        return _fail(str(err))

    budget = Budget(args.budget, args.max_env_steps or ENV_STEPS_PER_CALL * args.budget)
    began = time.perf_counter()  # training runs on one torch thread (dt.online.agents)
    result = module.train(make_env, method_args, args.seed, budget, progress=args.progress)
    elapsed = time.perf_counter() - began

    log = oracle.log[:args.budget]  # a method may overshoot by a few calls (dt/online/ppo.py)
    names = oracle.names
    curve = report.top_k_curve([c.score for c in log])
    best = report.best_rows(log, names, args.top)
    out.mkdir(parents=True, exist_ok=True)
    best_columns = list(best[0]) if best else ["rank", "smiles", "score", *names, "oracle_call"]
    write_csv(str(out / "best.csv"), best, best_columns)
    log_columns = ["call", "smiles", "score", *(names if len(names) > 1 else [])]
    write_csv(str(out / "oracle_calls.csv"), report.log_rows(log, names), log_columns)
    title = f"{args.method} on {args.objective} (seed {args.seed}, budget {args.budget})"
    if len(log) < args.budget:
        title += f"\nstopped at {len(log)} calls by the {result.stopped_by}"
    report.plot_top_curve(str(out / "top10.png"), curve, args.budget, title)
    top10 = float(curve[-1]) if len(curve) and curve[-1] == curve[-1] else None
    summary = {
        "method": args.method, "objective": oracle.objectives.to_json(),
        "weights": oracle.weights.tolist(), "seed": args.seed, "budget": args.budget,
        "oracle_calls": len(log), "env_steps": result.env_steps,
        "episodes": len(result.episode_returns), "stopped_by": result.stopped_by,
        "best_score": best[0]["score"] if best else None,
        "best_smiles": best[0]["smiles"] if best else None, "top10_mean": top10,
        "auc_top10": report.auc(curve, args.budget) if len(curve) else None,
        "wall_seconds": round(elapsed, 1),
        "args": dataclasses.asdict(args), "method_args": dataclasses.asdict(method_args),
        "history": result.history,
    }
    written = "best.csv, oracle_calls.csv, top10.png, summary.json"
    if result.save is not None:  # dt-online: the fine-tuned checkpoint, for generate.py
        result.save(out / "model")
        summary["model"] = str(out / "model")
        written += ", model/"
    write_json(str(out / "summary.json"), summary)
    print(f"{args.method}: {len(log)} oracle calls, {result.env_steps} environment steps, "
          f"{len(result.episode_returns)} episodes in {elapsed:.1f} s (stopped by the "
          f"{result.stopped_by})")
    if top10 is not None:
        print(f"best {best[0]['score']:.4f} {best[0]['smiles']}; top-10 mean {top10:.4f}, "
              f"AUC top-10 {summary['auc_top10']:.4f}")
    print(f"wrote {out}/{written}")
    return 0


if __name__ == "__main__":
    run(main, "interrupted (no output written)")
