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

import dataclasses
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run from a checkout

from dt.online.methods import METHODS, method_module, method_settings  # noqa: E402
from dt.utils.cli import output_problem, quiet_interrupts, run, storage_errors  # noqa: E402
from dt.utils.parser import (HELP_MARKDOWN, Group, Parser, UsageError,  # noqa: E402
                             usage_error)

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


METHOD_NOTE = ("Each method has its own flags: "
               + ", ".join(f"--method {m} --help" for m in METHODS) + f" (default {DEFAULT_METHOD}).")


def build_parser(method: str | None = None) -> Parser:
    """online.py's command line: the run's settings and, for ``method``, its Args (None:
    the run's alone, which is what --help shows without --method)."""
    groups = [Group(OnlineArguments, "the run")]
    if method is not None:
        groups.append(Group(method_settings(method),
                            f"{method} ({METHODS[method].replace('.', '/')}.py)"))
    return Parser("online.py", groups, description=__doc__.split("\n\n")[0],
                  more="" if method else METHOD_NOTE)


def method_of(argv: list[str]) -> str | None:
    """The --method of ``argv`` (the default when it names none), or None for an unknown one."""
    name = DEFAULT_METHOD
    for i, a in enumerate(argv):
        if a == "--method" and i + 1 < len(argv):
            name = argv[i + 1]
        elif a.startswith("--method="):
            name = a.split("=", 1)[1]
    return name if name in METHODS else None


def markdown() -> str:
    """docs/cli.md's section: the run's flags, then each method's."""
    parts = [build_parser().markdown()]
    for m in METHODS:
        group = build_parser(m).groups[1]
        parts.append(Parser(f"online.py --method {m}", [group]).markdown(level=3))
    return "\n".join(parts)


def parse(argv: list[str] | None) -> tuple[OnlineArguments, object]:
    """(OnlineArguments, the method's Args) from the command line; UsageError if bad."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if HELP_MARKDOWN in argv:
        print(markdown())
        raise SystemExit(0)
    method = method_of(argv)
    if method is None:  # the run's parser names the choices
        build_parser().parse(argv)
    return build_parser(method).parse(argv)


if __name__ == "__main__":
    quiet_interrupts()  # Ctrl-C while the imports below load: stop, no traceback
    try:  # --help (a method's too), --help_markdown and a bad command line, before torch
        parse(None)
    except UsageError as err:
        sys.exit(usage_error(err))


def _fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


@storage_errors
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
        return usage_error(err)
    out = Path(args.out)
    problem = output_problem(out, directory=True)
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
