#!/usr/bin/env python
"""Offline against online at equal oracle budgets: random search, REINFORCE, A2C, MaskablePPO,
the offline Decision Transformer and its online fine-tuning (dt-online) on the same tasks.

    python bench/online.py                   # full: budgets 1,000/5,000/20,000, 4 tasks, 3 seeds
    python bench/online.py --quick           # budget 1,000, qed and plogp, 2 seeds (< 15 min)
    python bench/online.py --tasks similarity --budgets 5000 --seeds 3

Oracle calls are counted as ``online.py`` counts them: every molecule scored for the first
time in a run, intermediate states included (``dt.online.env.Oracle``). The methods:

* ``random``: molecules drawn without replacement from --random_corpus (MOSES train by
  default, not the embedded corpus the DT's datasets come from), one call each.
* ``reinforce``, ``a2c``, ``ppo``: ``dt.online.reinforce``, ``dt.online.a2c``, ``dt.online.ppo`` with their
  default settings, on the shipped prior's grammar, stopped at the budget or after
  ENV_STEPS_PER_CALL x budget environment steps (a policy that only remakes molecules it has
  scored spends no calls; ``online.py``'s default cap is 100 x, too slow for 20,000 calls).
* ``reinvent``: ``dt.online.reinvent`` (REINVENT from the shipped prior, PMO's settings), one call per
  new finished molecule; its step cap is REINVENT_STEPS_PER_CALL x budget (a molecule takes
  about 40 steps, so 20 x would stop it at half its budget with every molecule new).
* ``dt-offline``: a DT fine-tuned from the prior (``train.py``'s default init) on a dataset
  of the embedded corpus's first molecules, as many as make about ``budget`` distinct scored
  states (train and validation splits), then sampled in batches of DT_ROLLOUTS closed-loop
  rollouts at one fixed target, the dataset's best plus ``dt.online.odt``'s boost (0.5 return sd),
  until its own calls reach the budget. Its row counts the generation's calls only; the row
  ``dt-offline+data`` puts the dataset's scored states first in the log (its molecules count
  as found), so that run spent dataset + budget calls and its AUC is over that total.
* ``dt-online``: ``dt.online.odt`` from that same checkpoint, its buffer seeded with the dataset,
  for ``budget`` online calls (the dataset's cost comes on top, as for dt-offline+data).

Per run: the AUC of the top-10 mean against oracle calls (``dt.online.outputs.auc``: the
curve's mean over calls 1..budget, its last value held after a run that stopped early, as in
PMO, Gao et al. 2022, whose published sums over its 23 tasks are REINVENT 14.2 and Graph GA
13.75, other tasks, for orientation only), top-1/10/100 (``dt.chem.metrics.top_k``), the internal
diversity of the best 100 (``dt.chem.metrics.internal_diversity``), their QED and SA means and
PAINS + Brenk pass rate (``dt.chem.metrics.drift_profile``), and wall time. Each cell is
mean +- sd over the seeds. Datasets and models are cached under --work_dir by a hash of what
determines them (``bench/quality_cache.py``), so a rerun reuses them. Each finished run's
record is cached too (``--work_dir``/runs), keyed by everything that determines it and by a
hash of the code that ran it (``dt/`` and this bench): an interrupted or partial profile
resumes where it stopped, and a run is never reused across a change of that code
(``--rerun`` ignores the cache).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
import warnings
from dataclasses import asdict
from functools import lru_cache
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.append(str(Path(__file__).resolve().parent))  # quality_cache, also when imported

from dt.utils.cli import machine_info  # noqa: E402
from dt.generate.report import fmt, markdown, write_json  # noqa: E402
from quality_cache import ROOT, config_hash, determining, ensure_model  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"
METHODS = ("random", "reinforce", "a2c", "ppo", "reinvent", "dt-offline", "dt-online")
TASKS = ("qed", "plogp", "desirability", "similarity")
SIMILARITY_THRESHOLD = 0.4
ENV_STEPS_PER_CALL = 20  # the step cap of the RL agents and the DT's sampling: this x budget
REINVENT_STEPS_PER_CALL = 100  # REINVENT's: about 2.5 sampled molecules per budgeted call
DT_ROLLOUTS = 64  # dt-offline: rollouts per sampling batch
DT_TEMPERATURE = 0.7  # both DT methods (DESIGN.md: 0.7 halved 1.0's calibration error)

PROFILES = {
    "full": {"budgets": "1000,5000,20000", "tasks": ",".join(TASKS), "seeds": 3,
             "methods": ",".join(METHODS), "steps": 500, "batch_size": 32},
    "quick": {"budgets": "1000", "tasks": "qed,plogp", "seeds": 2,
              "methods": ",".join(METHODS), "steps": 150, "batch_size": 32},
    "smoke": {"budgets": "40", "tasks": "qed", "seeds": 1, "methods": ",".join(METHODS),
              "steps": 2, "batch_size": 8},
}
# Rough seconds on two quiet CPU cores, for the estimate printed before a run (a machine
# busy with other jobs took about 4 times as long).
COST = {"random_s_per_call": 0.002, "rl_s_per_step": 0.0004, "dt_s_per_call": 0.004,
        "build_s_per_molecule": 0.06, "train_s_per_step": 0.3, "odt_s_per_call": 0.02,
        "reinvent_s_per_call": 0.02}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Profiles (full / --quick / --smoke): " + "; ".join(
                                    f"{k}: budgets {v['budgets']}, tasks {v['tasks']}, "
                                    f"{v['seeds']} seed(s), {v['steps']} DT training steps"
                                    for k, v in PROFILES.items()))
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="budget 1,000, qed and plogp, 2 seeds")
    mode.add_argument("--smoke", action="store_true", help="tiny budgets, for tests only")
    p.add_argument("--budgets", default=None, help="comma-separated oracle-call budgets")
    p.add_argument("--tasks", default=None, help=f"comma-separated subset of {','.join(TASKS)}")
    p.add_argument("--methods", default=None,
                   help=f"comma-separated subset of {','.join(METHODS)}")
    p.add_argument("--seeds", type=int, default=None, help="seeds per cell (0, 1, ...)")
    p.add_argument("--steps", type=int, default=None, help="DT training steps")
    p.add_argument("--batch_size", type=int, default=None, help="DT training batch")
    p.add_argument("--random_corpus", default=str(SHARED / "moses_train.csv.gz"),
                   help="the molecules random search draws from")
    p.add_argument("--test_corpus", default=str(SHARED / "moses_test.csv.gz"),
                   help="the similarity task's start molecule: the lowest-QED one of 100 "
                        "drawn from it (seed 0)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="dataset-build worker processes")
    p.add_argument("--work_dir", default=None, help="cached datasets, models and objective "
                   "specs (default bench/out/online-work)")
    p.add_argument("--json", default=None, help="output JSON (default bench/out/online.json, "
                   "online-quick.json, online-smoke.json)")
    p.add_argument("--plot_dir", default=None, help="PNGs, one per task (default bench/out)")
    p.add_argument("--rerun", action="store_true",
                   help="run every cell again instead of reusing cached run records")
    p.add_argument("--no_progress", action="store_true", help="hide the progress bar")
    args = p.parse_args(argv)
    args.mode = "smoke" if args.smoke else "quick" if args.quick else "full"
    for k, v in PROFILES[args.mode].items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    try:
        args.budget_list = sorted({int(b) for b in str(args.budgets).split(",") if b.strip()})
    except ValueError:
        p.error(f"--budgets must be integers, got {args.budgets!r}")
    if not args.budget_list or min(args.budget_list) < 1:
        p.error("--budgets needs at least one budget of at least 1 call")
    args.task_list = _names(p, args.tasks, TASKS, "--tasks")
    args.method_list = _names(p, args.methods, METHODS, "--methods")
    if args.seeds < 1 or args.steps < 1 or args.batch_size < 1 or args.workers < 1:
        p.error("--seeds, --steps, --batch_size and --workers must be at least 1")
    if "random" in args.method_list and not Path(args.random_corpus).is_file():
        p.error(f"--random_corpus {args.random_corpus} not found")
    if "similarity" in args.task_list and not Path(args.test_corpus).is_file():
        p.error(f"--test_corpus {args.test_corpus} not found")
    args.work_dir = Path(args.work_dir or ROOT / "bench" / "out" / "online-work")
    suffix = {"full": "", "quick": "-quick", "smoke": "-smoke"}[args.mode]
    args.json = Path(args.json or ROOT / "bench" / "out" / f"online{suffix}.json")
    args.plot_dir = Path(args.plot_dir or ROOT / "bench" / "out")
    args.suffix = suffix
    return args


def _names(p: argparse.ArgumentParser, text: str, known: tuple, flag: str) -> list[str]:
    names = list(dict.fromkeys(t.strip() for t in str(text).split(",") if t.strip()))
    unknown = [t for t in names if t not in known]
    if unknown or not names:
        p.error(f"{flag}: unknown {unknown}; choose from {','.join(known)}")
    return names


# ----------------------------------------------------------------------------- tasks


def task_objective(task: str, args) -> str:
    """The objective spec of a task: a score name, or a spec file written under --work_dir.

    desirability: the composite (aggregated) entry of examples/objective_spec.json alone.
    similarity: QED where the Tanimoto similarity (Morgan r2) to a MOSES test molecule is at
    least 0.4, else 0: a geometric aggregate of QED and a step transform of the similarity,
    the step's weight tiny so that the aggregate is QED itself where the step is 1.
    """
    if task in ("qed", "plogp"):
        return task
    if task == "desirability":
        spec = json.loads((ROOT / "examples" / "objective_spec.json").read_text())
        entry = next(o for o in spec["objectives"] if "aggregate" in o)
        objectives = [entry]
    else:
        objectives = [{"name": "qed_sim", "aggregate": "geometric", "components": [
            {"name": "qed", "weight": 1.0},
            {"name": "similarity", "reference": start_molecule(args.test_corpus),
             "weight": 1e-6, "transform": {"type": "step", "low": SIMILARITY_THRESHOLD}}]}]
    path = args.work_dir / "specs" / f"{task}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, {"objectives": objectives})
    return str(path)


@lru_cache(maxsize=2)
def start_molecule(test_corpus: str, sample: int = 100) -> str:
    """The similarity task's reference: of ``sample`` MOSES test molecules drawn with seed 0,
    the one of lowest QED (the most room to improve, as the constrained-optimisation tasks
    of JT-VAE and PMO pick poor start molecules)."""
    from dt.chem.molecules import to_mol
    from dt.data.corpus import sample_smiles
    from dt.chem.scores import score_mol

    smiles = sample_smiles(test_corpus, sample, 0)
    qed = [score_mol("qed", to_mol(s)) for s in smiles]
    return smiles[int(np.nanargmin(qed))]


# ----------------------------------------------------------------------------- datasets


def molecules_for_budgets(budgets: list[int]) -> dict[int, int]:
    """Corpus lines (the embedded corpus, in order) whose molecules pass through about
    ``budget`` distinct states, each budget; counted with the prior's grammar, no scoring."""
    from dt.data.corpus import DEFAULT_CORPUS, read_smiles
    from dt.online.env import load_grammar
    from dt.mdp.grammar import GrammarError

    grammar, seen, out, lines = load_grammar(), set(), {}, 0
    for smi in read_smiles(DEFAULT_CORPUS):
        lines += 1
        try:
            actions = grammar.encode(smi)[0] if smi else []
        except GrammarError:
            actions = []  # the build rejects it too
        state = grammar.new_state()
        for a in actions:
            if grammar.apply(state, a) and state.smiles():
                seen.add(state.smiles())
        for b in budgets:
            if b not in out and len(seen) >= b:
                out[b] = lines
        if len(out) == len(budgets):
            break
    return {b: out.get(b, lines) for b in budgets}


def dataset_config(args, objective: str, molecules: int):
    """The BuildConfig of a task's DT dataset (``out`` still to be set)."""
    from dt.data.corpus import DEFAULT_CORPUS
    from dt.data.builder import BuildConfig

    return BuildConfig(input=str(DEFAULT_CORPUS), objective=objective, out=".",
                       max_molecules=molecules, workers=args.workers, seed=0, val_fraction=0.05,
                       progress=False, overwrite=True,
                       # dense: every state scored, so the dataset's log counts oracle calls
                       # as the online methods do (dataset_log sums the rewards)
                       rewards="dense")


def ensure_dataset(args, task: str, objective: str, molecules: int, log) -> tuple[Path, dict]:
    """Build (or reuse) the task's dataset of the corpus's first ``molecules`` molecules."""
    from dt.data.builder import build_dataset

    cfg = dataset_config(args, objective, molecules)
    key = determining(asdict(cfg))
    out = args.work_dir / "datasets" / f"{task}-{molecules}-{config_hash(key)}"
    record = out.with_name(out.name + ".bench.json")
    if (out / "build.json").is_file() and record.is_file():
        info = json.loads(record.read_text())
        if info.get("config") == json.loads(json.dumps(key)):
            return out, {**info, "reused": True}
    log(f"  dataset: building {out.name} ({molecules} molecules) ...")
    cfg.out = str(out)
    t0 = time.perf_counter()
    build_dataset(cfg)
    info = {"dir": str(out), "config": key, "molecules": molecules,
            "build_s": round(time.perf_counter() - t0, 1)}
    write_json(record, info)
    return out, {**info, "reused": False}


def dataset_log(data) -> list:
    """The dataset's scored states as oracle calls, in build order (train, then validation):
    each molecule first reached by an episode, its values the cumulative rewards."""
    from dt.online.env import OracleCall
    from dt.mdp.grammar import Grammar
    from dt.mdp.objectives import ObjectiveSet

    grammar = Grammar.from_json(data.meta.grammar)
    weights = ObjectiveSet.from_json(data.meta.objectives).signs()
    seen, log = set(), []
    for ep in (data.train, data.validation):
        if ep is None:
            continue
        for i in range(len(ep)):
            lo, hi = ep.offsets[i], ep.offsets[i + 1]
            values = np.cumsum(ep.rewards[lo:hi].astype(np.float64), 0)  # [T, K] f(s_t+1)
            state = grammar.new_state()
            for t, a in enumerate(ep.actions[lo:hi]):
                if grammar.apply(state, int(a)) and state.smiles() not in seen:
                    seen.add(state.smiles())
                    log.append(OracleCall(len(log) + 1, state.smiles(), values[t].copy(),
                                          float(weights @ values[t])))
    return log


def prepend(first: list, then: list) -> list:
    """One log of ``first`` followed by the molecules of ``then`` not in it, renumbered."""
    from dt.online.env import OracleCall

    seen = {c.smiles for c in first}
    rest = [c for c in then if c.smiles not in seen]
    return [OracleCall(i + 1, c.smiles, c.values, c.score) for i, c in enumerate(first + rest)]


# ----------------------------------------------------------------------------- methods


@lru_cache(maxsize=1)
def random_pool(path: str) -> tuple[str, ...]:
    """The non-empty SMILES of the random-search corpus, read once per process."""
    from dt.data.corpus import read_smiles
    return tuple(s for s in read_smiles(path) if s)


def run_random(objective: str, budget: int, seed: int, corpus: str) -> list:
    """Random search: seeded draws without replacement from the corpus, one call each."""
    from dt.chem.molecules import canonical_smiles, quiet_rdkit, to_mol
    from dt.online.env import Oracle
    from dt.mdp.objectives import ObjectiveSet

    oracle = Oracle(ObjectiveSet.parse(objective))
    pool = random_pool(corpus)
    order = np.random.default_rng(seed).permutation(len(pool))
    with quiet_rdkit():
        for i in order:
            if oracle.calls >= budget:
                break
            mol = to_mol(pool[i])
            key = canonical_smiles(mol) if mol is not None else None
            if key:
                oracle.score_mol(mol, key)
    return oracle.log


def run_agent(method: str, objective: str, budget: int, seed: int, odt_args=None) -> tuple:
    """An online method through its Python API, as ``online.py`` runs it; (log, TrainResult)."""
    from dt.online.agents import Budget, method_module
    from dt.online.env import MolEditEnv, Oracle, load_grammar
    from dt.mdp.objectives import ObjectiveSet

    module = method_module(method)
    method_args = odt_args if method == "dt-online" else module.Args()
    oracle = Oracle(ObjectiveSet.parse(objective))
    grammar = load_grammar(module.grammar_source(method_args)
                           if hasattr(module, "grammar_source") else None)

    def make_env() -> MolEditEnv:
        return MolEditEnv(oracle=oracle, grammar=grammar, illegal_action="raise")

    result = module.train(make_env, method_args, seed,
                          Budget(budget, step_cap(method, budget)), progress=False)
    return oracle.log[:budget], result  # PPO may overshoot by a few calls


def step_cap(method: str, budget: int) -> int:
    """The environment-step cap of a run at ``budget`` oracle calls."""
    return (REINVENT_STEPS_PER_CALL if method == "reinvent" else ENV_STEPS_PER_CALL) * budget


def run_dt_offline(model_dir: Path, budget: int, seed: int) -> tuple[list, dict]:
    """Sample the offline model at one fixed target until its calls reach the budget (or the
    step cap); (log, {"target", "rollouts", "env_steps", "stopped_by"})."""
    import torch

    from dt.online.agents import Budget, Meter, one_thread
    from dt.online.env import Oracle
    from dt.online.odt import Args as OdtArgs, BudgetSpent, OracleScorer, target_returns
    from dt.generate.policy import Policy
    from dt.generate.config import GenerationConfig
    from dt.generate.rollout import rollout

    policy = Policy.load(str(model_dir))
    oracle = Oracle(policy.objectives)
    meter = Meter(oracle, Budget(budget, ENV_STEPS_PER_CALL * budget), False, "dt-offline")
    scorer = OracleScorer(oracle, meter)
    direction = np.where(oracle.weights < 0, -1.0, 1.0)
    # an empty buffer: the model's training best + the boost, held for the whole run
    target = target_returns(np.zeros((0, 0)), policy, direction, OdtArgs(model=str(model_dir)))
    rollouts, i = 0, 0
    with torch.random.fork_rng(devices=[]), one_thread():
        while not meter.budget.spent(oracle.calls, meter.env_steps):
            seed_i = int(np.random.SeedSequence([seed, i]).generate_state(1)[0] & 0x7FFFFFFF)
            cfg = GenerationConfig(temperature=DT_TEMPERATURE, batch_size=DT_ROLLOUTS, seed=seed_i)
            try:
                outs = rollout(policy, np.tile(target, (DT_ROLLOUTS, 1)), cfg, scorer)
            except BudgetSpent:
                break
            meter.step(sum(r.steps for r in outs))
            rollouts += len(outs)
            i += 1
    meter.close()
    return oracle.log[:budget], {"target": target.tolist(), "rollouts": rollouts,
                                 "env_steps": meter.env_steps, "stopped_by": meter.stopped_by}


# ----------------------------------------------------------------------------- measures


def measure(log: list, budget: int) -> dict:
    """The figures of one run's oracle log against its budget (see the module doc)."""
    from dt.chem.metrics import drift_profile, internal_diversity, top_k
    from dt.online.outputs import auc, top_k_curve

    scores = [c.score for c in log]
    curve = top_k_curve(scores)
    best = [c.smiles for c in sorted((c for c in log if c.score == c.score),
                                     key=lambda c: (-c.score, c.call))[:100]]
    prof = drift_profile(best) if best else {}
    n = len(curve)
    at = np.unique(np.linspace(0, n - 1, min(n, 200)).astype(int)) if n else np.zeros(0, int)
    return {"calls": n, "auc_top10": auc(curve, budget) if n else math.nan,
            **top_k([c.smiles for c in log], scores), "intdiv": internal_diversity(best),
            "qed_mean": prof.get("qed_mean", math.nan), "sa_mean": prof.get("sa_mean", math.nan),
            "pass_all": prof.get("pass_all", math.nan),
            "best_smiles": best[0] if best else None,
            "curve": {"calls": (at + 1).tolist(), "top10": np.round(curve[at], 5).tolist()}}


def run_cell(args, task: str, objective: str, budget: int, seed: int, method: str,
             dt: dict | None) -> dict:
    """One run: a method on a task at a budget and seed; its measured record."""
    if method == "random":
        random_pool(args.random_corpus)  # read once per process, outside the run's wall time
    t0 = time.perf_counter()
    info: dict = {}
    if method == "random":
        log = run_random(objective, budget, seed, args.random_corpus)
    elif method == "dt-offline":
        log, info = run_dt_offline(dt["model"], budget, seed)
    else:
        odt_args = None
        if method == "dt-online":
            from dt.online.odt import Args as OdtArgs
            odt_args = OdtArgs(model=str(dt["model"]), dataset=str(dt["dataset"]),
                               temperature=DT_TEMPERATURE)
        log, result = run_agent(method, objective, budget, seed, odt_args)
        info = {"env_steps": result.env_steps, "stopped_by": result.stopped_by,
                "episodes": len(result.episode_returns)}
    wall = time.perf_counter() - t0
    rec = {**measure(log, budget), **info, "wall_s": round(wall, 1)}
    out = {method: rec}
    if method in ("dt-offline", "dt-online"):
        rec["dataset_calls"] = len(dt["log"])
        rec["wall_with_data_s"] = round(wall + dt["build_s"] + dt["train_s"], 1)
        # how much of the top 10 the DT only remade: molecules its dataset already holds
        known = {c.smiles for c in dt["log"]}
        top = sorted((c for c in log if c.score == c.score), key=lambda c: (-c.score, c.call))
        rec["top10_in_data"] = (sum(c.smiles in known for c in top[:10]) / min(len(top), 10)
                                if top else math.nan)
        rec["data_top10"] = dt["info"]["top10"]
    if method == "dt-offline":  # the same run with the dataset's cost counted
        with_data = measure(prepend(dt["log"], log), len(dt["log"]) + budget)
        out["dt-offline+data"] = {**with_data, "dataset_calls": len(dt["log"]),
                                  "wall_s": rec["wall_with_data_s"]}
    return out


def prepare_dt(args, task: str, objective: str, budget: int, molecules: int, seed: int,
               log) -> dict:
    """The dataset (built once per task and budget) and the model (one per seed)."""
    from dt.data.dataset import load_trajectories
    from dt.online.outputs import top_k_curve

    ds_dir, ds_info = ensure_dataset(args, task, objective, molecules, log)
    data = load_trajectories(str(ds_dir))
    margs = SimpleNamespace(steps=args.steps, eval_steps=max(args.steps // 4, 1), patience=0,
                            batch_size=args.batch_size, hidden_size=128, n_layer=4, n_head=4,
                            seed=seed, calibrate=0, device="cpu", no_progress=True,
                            models_dir=args.work_dir / "models", reuse=True)
    model = ensure_model(margs, f"{task}-{budget}", data, ds_info, "dt", log)
    scored = dataset_log(data)
    return {"dataset": ds_dir, "model": Path(model["dir"]), "log": scored,
            # what building and training cost when they ran, also when reused from the cache
            "build_s": ds_info["build_s"], "train_s": round(model["train"]["wall_s"], 1),
            "info": {"dir": str(ds_dir), "molecules": molecules,
                     "episodes": len(data.train) + len(data.validation or ()),
                     "scored_states": len(scored), "build_s": ds_info["build_s"],
                     "top10": float(top_k_curve([c.score for c in scored])[-1]),
                     "model": model["dir"], "train_steps": model["train"]["steps"]}}


# ----------------------------------------------------------------------------- run cache

CODE_DIRS = (ROOT / "dt", ROOT / "bench")
CODE_FILES = ("online.py", "quality_cache.py")  # of bench/; all of dt/


@lru_cache(maxsize=1)
def code_hash() -> str:
    """A hash of the code a run depends on: every ``dt/*.py`` and this bench's own files."""
    h = hashlib.sha256()
    files = sorted(CODE_DIRS[0].glob("*.py")) + [CODE_DIRS[1] / f for f in CODE_FILES]
    for f in files:
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _portable(path: str) -> str:
    """A path as a key: relative to the checkout when inside it, so another checkout
    shares the key."""
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def run_key(args, task: str, objective: str, budget: int, seed: int, method: str,
            molecules: int) -> dict:
    """Everything that determines one run's record (the cache key of ``--work_dir``/runs)."""
    obj_path = Path(objective)
    key = {"code": code_hash(), "task": task, "budget": budget, "seed": seed, "method": method,
           "objective": (json.loads(obj_path.read_text()) if obj_path.suffix == ".json"
                         and obj_path.is_file() else objective),
           "env_steps_per_call": step_cap(method, 1)}
    if method == "random":
        key["corpus"] = _portable(args.random_corpus)
    if method.startswith("dt"):
        build = determining(asdict(dataset_config(args, objective, molecules)))
        build["objective"] = key["objective"]  # its content, not the spec file's path
        key |= {"dataset": build, "steps": args.steps, "batch_size": args.batch_size,
                "rollouts": DT_ROLLOUTS, "temperature": DT_TEMPERATURE}
    return key


def run_path(args, key: dict) -> Path:
    return (args.work_dir / "runs"
            / f"{key['task']}-{key['budget']}-s{key['seed']}-{key['method']}-{config_hash(key)}.json")


def load_run(args, key: dict) -> dict | None:
    """The cached ``{"records", "dataset"}`` of a finished run with this key, or None."""
    path = run_path(args, key)
    try:
        cached = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return cached if cached.get("key") == json.loads(json.dumps(key)) else None


def save_run(args, key: dict, records: dict, dataset: dict | None) -> None:
    """Cache a finished run's records (atomically: a killed run leaves no partial file)."""
    write_json(run_path(args, key), {"key": key, "records": records, "dataset": dataset})


# ----------------------------------------------------------------------------- reporting

ROW_KEYS = ("calls", "auc_top10", "top1", "top10", "top100", "intdiv", "qed_mean", "sa_mean",
            "pass_all", "wall_s")
HEADER = ("budget", "method", "calls", "AUC top-10", "top-1", "top-10", "top-100", "IntDiv",
          "QED (top 100)", "SA (top 100)", "PAINS+Brenk", "wall s")
ROW_ORDER = ("random", "reinforce", "a2c", "ppo", "reinvent", "dt-offline", "dt-offline+data",
             "dt-online")


def aggregate(runs: list[dict]) -> dict:
    """{key: {"mean", "sd", "n"}} over the seeds' records (sd with ddof=1; NaN for one)."""
    out = {}
    for k in (*ROW_KEYS, "top10_in_data", "data_top10"):
        x = np.array([r[k] for r in runs if r.get(k) is not None], dtype=np.float64)
        x = x[np.isfinite(x)]
        out[k] = {"mean": float(x.mean()) if len(x) else math.nan,
                  "sd": float(x.std(ddof=1)) if len(x) > 1 else math.nan, "n": int(len(x))}
    return out


def _pm(cell: dict, digits: int = 3) -> str:
    """A cell "mean ± sd" (the mean alone for one seed; whole numbers with digits=0)."""
    if cell["n"] == 0:
        return "—"
    show = (lambda v: f"{v:.0f}") if digits == 0 else (lambda v: fmt(v, digits))
    text = show(cell["mean"])
    return text if not math.isfinite(cell["sd"]) else f"{text} ± {show(cell['sd'])}"


def task_markdown(task: str, summary: dict) -> str:
    rows = []
    for budget, by_method in summary.items():
        for m in ROW_ORDER:
            if m in by_method:
                a = by_method[m]
                rows.append([budget, m, _pm(a["calls"], 0), *(_pm(a[k]) for k in ROW_KEYS[1:-1]),
                             _pm(a["wall_s"], 0)])
    notes = [f"- budget {b}: the dataset's own top-10 {_pm(by[m]['data_top10'])}; of the top 10, "
             + ", ".join(f"{x} {_pm(by[x]['top10_in_data'], 2)}"
                         for x in ("dt-offline", "dt-online") if x in by)
             + " are molecules of the dataset" for b, by in summary.items()
             for m in [next((x for x in ("dt-offline", "dt-online") if x in by), None)] if m]
    return f"### {task}\n\n" + markdown(HEADER, rows) + ("\n\n" + "\n".join(notes)
                                                           if notes else "")


def plot_task(path: Path, task: str, runs: dict, budgets: list[int]) -> None:
    """PNG: top-10 mean against oracle calls, one panel per budget, the seeds' mean per
    method (dt-offline+data dashed, over its dataset + budget calls)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dt.utils.files import write_atomic

    fig, axes = plt.subplots(1, len(budgets), figsize=(5.5 * len(budgets), 4), dpi=110,
                             squeeze=False)
    for ax, budget in zip(axes[0], budgets):
        for j, m in enumerate(ROW_ORDER):
            recs = runs.get(str(budget), {}).get(m, [])
            if not recs:
                continue
            end = max(r["curve"]["calls"][-1] if r["curve"]["calls"] else 1 for r in recs)
            span = max(end, budget if m != "dt-offline+data" else end)
            x = np.linspace(1, span, 200)
            ys = [np.interp(x, r["curve"]["calls"], r["curve"]["top10"], left=np.nan)
                  for r in recs if r["curve"]["calls"]]
            if ys:
                ax.plot(x, np.nanmean(ys, 0), color=f"C{j}", label=m,
                        linestyle="--" if m.endswith("+data") else "-")
        ax.axvline(budget, color="grey", lw=0.8, alpha=0.5)
        ax.set_xlabel("oracle calls (distinct molecules scored)")
        ax.set_ylabel("mean score of the top 10")
        ax.set_title(f"{task}, budget {budget:,}", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(str(path), lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)


def estimate_s(args, molecules: dict[int, int]) -> float:
    """Rough seconds for the whole run on two quiet CPU cores (COST)."""
    total = 0.0
    for b in args.budget_list:
        per_seed = 0.0
        m = set(args.method_list)
        per_seed += COST["random_s_per_call"] * b if "random" in m else 0
        per_seed += sum(COST["rl_s_per_step"] * ENV_STEPS_PER_CALL * b * 0.5
                        for x in ("reinforce", "a2c", "ppo") if x in m)
        per_seed += COST["reinvent_s_per_call"] * b if "reinvent" in m else 0
        if m & {"dt-offline", "dt-online"}:
            per_seed += COST["train_s_per_step"] * args.steps * args.batch_size / 32
            per_seed += COST["dt_s_per_call"] * b if "dt-offline" in m else 0
            per_seed += COST["odt_s_per_call"] * b if "dt-online" in m else 0
            total += COST["build_s_per_molecule"] * molecules[b] * len(args.task_list)
        total += per_seed * args.seeds * len(args.task_list)
    return total


def main(argv=None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import datasets
    import transformers
    from tqdm.auto import tqdm

    from dt.utils.cli import bar_options
    transformers.logging.set_verbosity_error()
    datasets.disable_progress_bars()  # one bar: the runs'
    warnings.filterwarnings("ignore", message=".*use_cpu.*")

    def log(msg: str = "") -> None:
        tqdm.write(msg)
        sys.stdout.flush()

    t0 = time.perf_counter()
    needs_dt = bool({"dt-offline", "dt-online"} & set(args.method_list))
    molecules = molecules_for_budgets(args.budget_list)
    est = estimate_s(args, molecules)
    log(f"# molDT offline against online ({args.mode})\n")
    log(f"tasks {', '.join(args.task_list)}; budgets {', '.join(map(str, args.budget_list))}; "
        f"{args.seeds} seed(s); methods {', '.join(args.method_list)}; DT datasets of "
        + ", ".join(f"{molecules[b]} molecules (budget {b})" for b in args.budget_list)
        + f"; {args.steps} DT training steps")
    log(f"estimated time: ~{est / 60:.0f} min on two CPU cores (rough; cached datasets and "
        "models make it shorter)")
    objectives = {t: task_objective(t, args) for t in args.task_list}
    cells = [(t, b, s, m) for t in args.task_list for b in args.budget_list
             for s in range(args.seeds) for m in args.method_list]
    runs: dict = {t: {str(b): {} for b in args.budget_list} for t in args.task_list}
    datasets: dict = {t: {} for t in args.task_list}
    bar = tqdm(cells, desc="runs", unit="run", disable=args.no_progress, **bar_options())
    dt, dt_key, reused = None, None, 0
    for task, budget, seed, method in bar:
        bar.set_postfix_str(f"{task} {budget} s{seed} {method}", refresh=False)
        key = run_key(args, task, objectives[task], budget, seed, method, molecules[budget])
        cached = None if args.rerun else load_run(args, key)
        if cached is not None:
            records, reused = cached["records"], reused + 1
            if cached.get("dataset"):
                datasets[task][str(budget)] = cached["dataset"]
        else:
            if method.startswith("dt") and dt_key != (task, budget, seed):
                dt = prepare_dt(args, task, objectives[task], budget, molecules[budget], seed,
                                log)
                dt_key = (task, budget, seed)
                datasets[task][str(budget)] = dt["info"]
            records = run_cell(args, task, objectives[task], budget, seed, method, dt)
            save_run(args, key, records, dt["info"] if method.startswith("dt") else None)
        for name, rec in records.items():
            runs[task][str(budget)].setdefault(name, []).append({"seed": seed, **rec})
        best = runs[task][str(budget)][method][-1]
        log(f"  {task} budget {budget} seed {seed} {method}: {best['calls']} calls, top-10 "
            f"{fmt(best['top10'])}, AUC {fmt(best['auc_top10'])}, {best['wall_s']} s"
            + (" (cached run)" if cached is not None else ""))
    bar.close()
    summary = {t: {b: {m: aggregate(r) for m, r in by.items()} for b, by in runs[t].items()}
               for t in args.task_list}
    tables = [task_markdown(t, summary[t]) for t in args.task_list]
    plots = {}
    for t in args.task_list:
        plots[t] = str(args.plot_dir / f"online{args.suffix}-{t}.png")
        plot_task(Path(plots[t]), t, runs[t], args.budget_list)
    elapsed = time.perf_counter() - t0
    log("\n" + "\n\n".join(tables))
    log(f"\n{len(cells)} runs ({reused} reused from the cache) in {elapsed / 60:.1f} min "
        f"(estimate was {est / 60:.0f} min)")
    out = {
        "mode": args.mode, "command": " ".join(["bench/online.py", *(argv or sys.argv[1:])]),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "machine": machine_info(), "objectives": objectives,
        "similarity_start": (start_molecule(args.test_corpus)
                             if "similarity" in args.task_list else None),
        "env_steps_per_call": ENV_STEPS_PER_CALL,
        "reinvent_steps_per_call": REINVENT_STEPS_PER_CALL, "dt_temperature": DT_TEMPERATURE,
        "datasets": datasets if needs_dt else {}, "summary": summary, "runs": runs,
        "plots": plots, "markdown": "\n\n".join(tables),
        "pmo_reference": {"note": "PMO (Gao et al. 2022) sums of top-10 AUC over its 23 tasks "
                          "at 10,000 calls; other tasks, for orientation only",
                          "REINVENT": 14.2, "Graph GA": 13.75},
        "estimate_s": est, "cost_model": COST, "elapsed_s": round(elapsed, 1),
        "reused_runs": reused, "code_hash": code_hash(),
    }
    write_json(args.json, out)
    log(f"wrote {args.json} and {', '.join(plots.values())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
